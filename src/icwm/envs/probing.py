"""Active probing: task-agnostic motions that record interaction clips ``(o_s, a, o_e)``.

Each probe samples a target pose inside the workspace box (forward kinematics over the
joint limits, base frame: independent of the camera) and moves toward it in fixed-step
increments for ``clip_steps`` control steps (it need not reach it). Strategies (the
paper's comparison): ``random`` (position and orientation), ``xy`` (x, y only), ``z``
(height only), ``r`` (orientation only). Orientations are the robot's home orientation
(``env.home_quat()``: pointing down) composed with a small tilt and a turn about the
tool axis (``icwm.envs.probe_targets``, shared with the robot-side client), never an
absolute orientation, so a backend whose "down" is not the identity (LIBERO's Panda)
gets the same small motions.

Probing must not disturb the task: targets are raised above a safe height over the
tallest object (computed from privileged object poses and the true TCP, so a flange
spacer is accounted for), and afterwards the robot returns to its start pose.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from icwm.envs.controller import rot_from_quat, rotvec_from_rot
from icwm.envs.probe_targets import (
    ORIENT_TILT,
    ORIENT_YAW,
    PROBE_STRATEGIES,
    ProbeStrategy,
    check_strategy,
    strategy_tilt,
    target_position,
    target_rotation,
)
from icwm.geometry import quat_from_rot, rot_from_rotvec

SAFE_CLEARANCE = 0.06  # metres between the fingertips' path and the tallest object top

Clip = tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray]]
__all__ = [
    "ORIENT_TILT",
    "ORIENT_YAW",
    "PROBE_STRATEGIES",
    "ProbeStrategy",
    "home_quat",
    "probe_actions",
    "run_probe",
    "safe_height",
    "sample_probe_target",
    "strategy_tilt",
]


def home_quat(env) -> np.ndarray:
    """The robot's home orientation [4] (wxyz, base frame): ``env.home_quat()`` where the
    env defines it, else its current orientation."""
    fn = getattr(env, "home_quat", None)
    return np.asarray(fn() if fn is not None else env.ee_pose()[3:], np.float64)


def sample_probe_target(
    lo: np.ndarray,
    hi: np.ndarray,
    current_pose: np.ndarray,
    strategy: ProbeStrategy,
    rng: np.random.Generator,
    home: np.ndarray | None = None,
) -> np.ndarray:
    """Target pose [7] (base frame, pos + quat wxyz). lo/hi [3]: the workspace box;
    current_pose [7]: the position axes the strategy does not sample; home [4]: the
    orientation targets are relative to (default: current_pose's). See
    ``icwm.envs.probe_targets``: the tool axis stays within ``strategy_tilt`` of home's."""
    check_strategy(strategy)
    current_pose = np.asarray(current_pose, dtype=np.float64)
    home_rot = rot_from_quat(current_pose[3:] if home is None else home)
    target = np.empty(7)
    target[:3] = target_position(lo, hi, current_pose[:3], strategy, rng)
    target[3:] = quat_from_rot(target_rotation(home_rot, strategy, rng))
    return target


def probe_actions(env, target: np.ndarray, n_steps: int = 5, step_size: float = 0.5) -> np.ndarray:
    """[n_steps, 7] fixed-step increments from the current pose toward ``target`` [7].

    Each step moves ``step_size`` (a fraction of the max action) along the straight line
    to the target, less on the last one; planned by dead reckoning from the controller's
    own target. The gripper column holds the current gripper command.
    """
    if not 0.0 < step_size <= 1.0:
        raise ValueError(f"step_size must be in (0, 1], got {step_size}")
    ctl = env.controller
    max_pos, max_rot = ctl.cfg.max_pos_step, ctl.cfg.max_rot_step
    pos = env.ee_pose()[:3].copy()
    rot = rot_from_quat(env.ee_pose()[3:])
    goal_rot = rot_from_quat(target[3:])
    actions = np.zeros((n_steps, 7))
    for k in range(n_steps):
        dp = (target[:3] - pos) / max_pos
        n = np.linalg.norm(dp)
        dp = dp * (step_size / n) if n > step_size else dp
        dr = rotvec_from_rot(goal_rot @ rot.T) / max_rot
        n = np.linalg.norm(dr)
        dr = dr * (step_size / n) if n > step_size else dr
        actions[k, :3], actions[k, 3:6], actions[k, 6] = dp, dr, ctl.gripper
        pos = pos + dp * max_pos
        rot = rot_from_rotvec(dr * max_rot) @ rot
    return np.clip(actions, -1.0, 1.0)


def safe_height(env) -> float:
    """Lowest nominal-TCP z (base frame) that keeps the fingertips SAFE_CLEARANCE above
    every object (privileged: object poses and the true TCP)."""
    tops = [p[2] for p in env.object_poses().values()]
    spacer_drop = env.ee_pose()[2] - env.tcp_pos()[2]  # > 0 with a spacer
    return float(max(tops) + 0.03 + SAFE_CLEARANCE + spacer_drop)


def run_probe(
    env,
    n_probes: int = 20,
    strategy: ProbeStrategy = "random",
    rng: np.random.Generator | None = None,
    clip_steps: int = 5,
    step_size: float = 0.5,
    restore: bool = True,
    snapshot: Callable[[Any], Any] | None = None,
) -> list[Clip]:
    """Record ``n_probes`` clips ``(o_start, actions [clip_steps, 7], o_end)`` under the
    env's current psi, then return to the start.

    restore=True puts the simulator back into its exact start state (what driving back
    achieves on a real robot, without the drift); restore=False drives back with
    actions, as on hardware. Either way the task objects are not touched.
    snapshot(env): what a clip records as o_start / o_end instead of the env's observation
    (e.g. every camera of a rig at once, ``env.render_views``).
    """
    check_strategy(strategy)
    rng = rng if rng is not None else np.random.default_rng()
    start_state = env.get_state()
    start_pose = env.ee_pose()
    home = home_quat(env)
    lo, hi = env.workspace_bounds()
    lo = lo.copy()
    lo[2] = max(lo[2], safe_height(env))
    hi = np.maximum(hi, lo)
    obs = _plain(env.observe()) if snapshot is None else snapshot(env)
    clips: list[Clip] = []
    for _ in range(n_probes):
        target = sample_probe_target(lo, hi, env.ee_pose(), strategy, rng, home)
        actions = probe_actions(env, target, clip_steps, step_size)
        start = obs
        for a in actions:
            obs, *_ = env.step(a)
        obs = _plain(obs) if snapshot is None else snapshot(env)
        clips.append((start, actions.astype(np.float32), obs))
    if restore:
        env.set_state(start_state)
    else:
        _drive_back(env, start_pose, step_size)
        env.steps = int(start_state[0])
    return clips


def _plain(obs):
    """A dict of the observation now (an env with lazily rendered images, e.g. LIBERO's
    ``lazy_images``, renders only the clip boundaries' frames, read here)."""
    return obs if isinstance(obs, dict) else dict(obs)


def _drive_back(env, pose: np.ndarray, step_size: float, max_steps: int = 60) -> None:
    """Closed-loop return: go up to the safe height, across, then down to ``pose``."""
    safe = max(safe_height(env), pose[2])
    for phase in ("up", "across", "down"):
        for _ in range(max_steps):
            cur = env.ee_pose()
            goal = pose.copy()
            if phase == "up":
                goal[:2], goal[2] = cur[:2], max(cur[2], safe)
            elif phase == "across":
                goal[2] = max(cur[2], safe)
            err = np.linalg.norm(goal[:3] - cur[:3])
            if err < 0.002:
                break
            env.step(probe_actions(env, goal, 1, step_size)[0])
    for _ in range(20):  # settle on the start pose (orientation converges last)
        env.step(probe_actions(env, pose, 1, step_size)[0])
