"""``SimRobot``: the simulated tabletop behind the ``RobotInterface``, so the whole deployment
path (probe -> serve -> act) can be exercised without hardware.

    from icwm.envs import make_env
    robot = SimRobot(make_env("tabletop", task="reach_red_block", obs_mode="keypoints"))
    client.probe(robot); client.infer(robot.get_observation(), robot.instruction)

The env (and so MuJoCo) is passed in; this module imports neither, so ``icwm.client``
stays light. ``home()`` restores the robot's start state exactly (``home="reset"``, the
simulator's privilege, which also leaves the task's objects and step counter as they were
before probing), or drives back toward the start pose like a real arm (``home="move"``).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from icwm.client.robot import step_toward


class SimRobot:
    """Implements ``icwm.client.robot.RobotInterface`` over a ``TabletopEnv``-like env
    (``reset``, ``step``, ``get_state``/``set_state``, ``proprio``, ``workspace_bounds``,
    ``cfg.controller``)."""

    def __init__(
        self,
        env: Any,
        seed: int | None = None,
        init_state: int | None = None,
        home: Literal["reset", "move"] = "reset",
        probe_min_z: float = 0.12,
        max_home_steps: int = 40,
    ):
        if home not in ("reset", "move"):
            raise ValueError(f"home must be 'reset' or 'move', got {home!r}")
        self.env = env
        self.home_mode = home
        self.probe_min_z = probe_min_z  # base-frame metres: probe above the task objects
        self.max_home_steps = max_home_steps
        self.success = False
        self.steps = 0  # every move_ee_delta, probing included
        self.reset(seed=seed, init_state=init_state)

    def reset(self, seed: int | None = None, init_state: int | None = None) -> dict:
        """A new episode; its start state becomes the home pose."""
        self._obs, info = self.env.reset(seed=seed, init_state=init_state)
        self.success = bool(info.get("success", False))
        self._home_state = self.env.get_state()
        self._home_pose = self.ee_pose()
        return self._obs

    @property
    def instruction(self) -> str:
        return self.env.instruction

    @property
    def action_scale(self) -> tuple[float, float]:
        c = self.env.cfg.controller
        return (c.max_pos_step, c.max_rot_step)

    def get_observation(self) -> dict[str, np.ndarray]:
        return self._obs

    def move_ee_delta(self, action: np.ndarray) -> None:
        self._obs, _, terminated, _, info = self.env.step(np.asarray(action, np.float32))
        self.success = bool(info.get("success", terminated))
        self.steps += 1

    def home(self) -> None:
        if self.home_mode == "reset":
            self.env.set_state(self._home_state)
            observe = getattr(self.env, "observe", None) or self.env._obs
            self._obs = observe()  # the restored state's observation
            return
        for _ in range(self.max_home_steps):
            if np.linalg.norm(self.ee_pose()[:3] - self._home_pose[:3]) < 0.005:
                break
            self.move_ee_delta(
                step_toward(self.ee_pose(), self._home_pose, self.action_scale, step=1.0)
            )

    def ee_pose(self) -> np.ndarray:
        """[6] nominal TCP position and roll-pitch-yaw in the base frame (from proprio)."""
        return np.asarray(self.env.proprio()[:6], np.float64)

    def workspace_box(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = (np.asarray(b, np.float64).copy() for b in self.env.workspace_bounds())
        lo[2] = min(max(lo[2], self.probe_min_z), hi[2])
        return lo, hi

    def object_poses(self) -> dict[str, np.ndarray]:
        return self.env.object_poses()
