"""The robot interface the client drives, and the active-probing routine built on it.

Probing (the paper's test-time protocol): ``n_probes`` times, sample a target inside the
robot's reachable workspace box (base frame, so it does not depend on the camera),
restricted by the strategy, and move toward it in ``clip_steps`` fixed-size increments
(it need not reach it). Each probe is one clip ``(o_start, a[clip_steps, 7], o_end)``.
Only numpy here: this runs on the robot computer.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

# numpy only, shared with the simulators' probing: the same targets and rotations
from icwm.envs.probe_targets import (
    ORIENT_TILT,
    ORIENT_YAW,
    PROBE_STRATEGIES,
    check_strategy,
    target_position,
    target_rotation,
)
from icwm.geometry import rot_from_rpy, rotvec_from_rot, rpy_from_rot

GRIPPER_OPEN = -1.0
__all__ = [
    "GRIPPER_OPEN",
    "ORIENT_TILT",
    "ORIENT_YAW",
    "PROBE_STRATEGIES",
    "RobotInterface",
    "probe",
    "rot_from_rpy",
    "rotvec_from_rot",
    "sample_probe_target",
    "step_toward",
]


@runtime_checkable
class RobotInterface(Protocol):
    """What a robot (real or simulated) offers the client. Poses are in the base frame."""

    def get_observation(self) -> dict[str, np.ndarray]:
        """The current observation dict ("image" [H, W, 3] uint8 or "keypoints" [K, 2]
        float32, optionally "proprio" [P] float32), as the served policy expects it."""

    def move_ee_delta(self, action: np.ndarray) -> None:
        """Execute one normalised action [7] in [-1, 1] (dx, dy, dz, droll, dpitch, dyaw,
        gripper) and return once the motion step is done."""

    def home(self) -> None:
        """Return to the start (home) pose."""

    def ee_pose(self) -> np.ndarray:
        """End-effector pose [6]: position (m) and roll-pitch-yaw (rad)."""

    def workspace_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo [3], hi [3]) metres: where probing targets may lie (from forward kinematics
        over the joint limits, clipped to the safe region above the task objects)."""

    @property
    def action_scale(self) -> tuple[float, float]:
        """(metres, radians) that an action component of 1.0 moves in one step."""


def sample_probe_target(
    lo: np.ndarray,
    hi: np.ndarray,
    current_pose: np.ndarray,
    strategy: str,
    rng: np.random.Generator,
    home_rpy: np.ndarray | None = None,
) -> np.ndarray:
    """A target pose [6] (position, roll-pitch-yaw), drawn as the simulators' probing draws
    it (``icwm.envs.probe_targets``, the same code): ``random``: position uniform in the
    box and the orientation ``home_rpy`` (default: the current one) composed with a small
    tool-frame tilt and turn; ``xy``/``z``: only those position axes move, the orientation
    is home's; ``r``: only the orientation. Position axes that stay keep the current value,
    raised to the box's floor (probing stays above the objects)."""
    check_strategy(strategy)
    current = np.asarray(current_pose, np.float64)
    home = current[3:6] if home_rpy is None else np.asarray(home_rpy, np.float64)
    target = np.empty(6)
    target[:3] = target_position(lo, hi, current[:3], strategy, rng)
    target[3:6] = rpy_from_rot(target_rotation(rot_from_rpy(home), strategy, rng))
    return target


def step_toward(
    current_pose: np.ndarray,
    target: np.ndarray,
    action_scale: tuple[float, float],
    step: float = 0.5,
    gripper: float = GRIPPER_OPEN,
) -> np.ndarray:
    """One normalised action [7] toward ``target``: the translation and the rotation (a
    base-frame rotation vector, as the controller reads droll/dpitch/dyaw) are each at most
    ``step`` action units, a fixed-size increment, and less when the target is closer."""
    if not 0.0 < step <= 1.0:
        raise ValueError(f"step must be in (0, 1], got {step}")
    pos_scale, rot_scale = action_scale
    current, target = np.asarray(current_pose, np.float64), np.asarray(target, np.float64)
    dp = (target[:3] - current[:3]) / pos_scale
    dr = rotvec_from_rot(rot_from_rpy(target[3:6]) @ rot_from_rpy(current[3:6]).T) / rot_scale
    for d in (dp, dr):
        n = float(np.linalg.norm(d))
        if n > step:
            d *= step / n
    return np.concatenate([dp, dr, [gripper]]).clip(-1.0, 1.0).astype(np.float32)


def probe(
    robot: RobotInterface,
    obs_key: str,
    n_probes: int = 20,
    clip_steps: int = 5,
    strategy: str = "random",
    step: float = 0.5,
    seed: int | None = None,
    on_frame: Callable[[np.ndarray, np.ndarray | None, bool], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the probing phase. Returns (start_obs [M, ...], actions [M, clip_steps, 7],
    end_obs [M, ...]). ``on_frame(obs, action_or_None, clip_end)`` is called for every
    frame (to stream them to the server while the robot moves). Ends at home."""
    if n_probes < 1 or clip_steps < 1:
        raise ValueError(f"n_probes and clip_steps must be >= 1, got {n_probes}, {clip_steps}")
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b, np.float64) for b in robot.workspace_box())
    starts, actions, ends = [], [], []

    def observe() -> np.ndarray:
        obs = robot.get_observation()
        if obs_key not in obs:
            raise KeyError(f"robot observation has no {obs_key!r}; it has {sorted(obs)}")
        return np.asarray(obs[obs_key])

    robot.home()
    home_rpy = robot.ee_pose()[3:6]
    for _ in range(n_probes):
        o_start = observe()
        if on_frame:
            on_frame(o_start, None, False)
        target = sample_probe_target(lo, hi, robot.ee_pose(), strategy, rng, home_rpy)
        clip = []
        for k in range(clip_steps):
            a = step_toward(robot.ee_pose(), target, robot.action_scale, step)
            robot.move_ee_delta(a)
            clip.append(a)
            obs = observe()
            if on_frame:
                on_frame(obs, a, k == clip_steps - 1)
        starts.append(o_start)
        actions.append(np.stack(clip))
        ends.append(obs)
    robot.home()
    return np.stack(starts), np.stack(actions), np.stack(ends)
