"""Scripted pick-and-place experts for ``libero_object`` and ``libero_spatial``.

They read privileged poses (``env.object_poses()``, ``env.ee_pose()``, base frame) and
the task's BDDL goal (``(In obj region)`` / ``(On obj target)``), and emit LIBERO OSC_POSE
delta actions: a P-controller toward way-points, orientation held at the start pose.
``act(obs)`` returns the next action [7]. Bowls (libero_spatial) are taken by the rim:
the fingers straddle the wall on the side where they close (world y at the home yaw).
"""

from __future__ import annotations

import numpy as np

from icwm.envs.libero.camera import axis_rotation, quat_to_mat
from icwm.envs.libero.env import MAX_POS_STEP, MAX_ROT_STEP, _axis_angle

SPEED = 1.0  # max fraction of the full action per step
OPEN, CLOSE = -1.0, 1.0


def goal_of(env) -> tuple[str, str, str]:
    """(predicate, object, target body) from the task's BDDL goal."""
    goal = env.env.env.parsed_problem["goal_state"]
    pred, obj, target = (str(x) for x in goal[0])
    for suffix in ("_contain_region", "_top_region", "_region"):
        if target.endswith(suffix) and target[: -len(suffix)] in env.object_poses():
            target = target[: -len(suffix)]
            break
    if pred.lower() not in ("in", "on") or obj not in env.object_poses():
        raise ValueError(
            f"no scripted expert for goal {goal!r} of {env.task}: experts cover the "
            "pick-and-place suites (libero_object, libero_spatial)"
        )
    return pred.lower(), obj, target


class PickPlaceExpert:
    """Above -> down -> close -> lift -> over the target -> lower -> open -> up."""

    LIFT = 0.20  # metres above the grasp point for carrying

    def __init__(self, env) -> None:
        self.env = env
        self.pred, self.obj, self.target = goal_of(env)
        self.is_bowl = "bowl" in self.obj
        self.reset()

    def reset(self) -> None:
        self.phase, self.timer, self.tries = 0, 0, 0
        self.rot0 = quat_to_mat(self.env.ee_pose()[3:])
        self.grasp, self.held = None, None
        self._plan_grasp()

    def _plan_grasp(self) -> None:
        """Grasp offset and yaw from the object's geometry (world-frame boxes of its
        geoms): close across the narrowest horizontal extent; bowls by the rim."""
        env = self.env
        sim = env._sim
        m, d = sim.model, sim.data
        bid = env._bodies[self.obj]
        corners = []
        for g in np.nonzero(m.geom_bodyid == bid)[0]:
            c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
            rot = d.geom_xmat[g].reshape(3, 3)
            corners.append(d.geom_xpos[g] + (c + signs * h) @ rot.T)
        pts = np.concatenate(corners) - env._base  # base frame
        centre = env.object_poses()[self.obj][:3]
        fingers = [
            d.xpos[m.body_name2id(n)] for n in ("gripper0_leftfinger", "gripper0_rightfinger")
        ]
        close_axis = np.array([*(fingers[0] - fingers[1])[:2], 0.0])
        close_axis /= np.linalg.norm(close_axis)
        xy = pts[:, :2] - pts[:, :2].mean(0)
        evals, evecs = np.linalg.eigh(xy.T @ xy)
        minor = np.array([*evecs[:, 0], 0.0])
        dyaw = 0.0
        if not self.is_bowl and evals[1] > 1.5 * evals[0]:  # elongated: align the fingers
            dyaw = np.arctan2(np.cross(close_axis, minor)[2], close_axis @ minor)
            dyaw = (dyaw + np.pi / 2) % np.pi - np.pi / 2  # the gripper is symmetric
        self.rot_goal = axis_rotation([0.0, 0.0, 1.0], dyaw) @ self.rot0
        zmin, ztop = pts[:, 2].min(), pts[:, 2].max()
        if self.is_bowl:  # fingers straddle the wall, closing radially
            radius = 0.5 * np.ptp(xy @ close_axis[:2]) - 0.012
            self.grasp_offset = close_axis * radius
            self.grasp_offset[2] = ztop - 0.02 - centre[2]
        else:
            z = max(zmin + 0.012, min(centre[2], ztop - 0.025))
            self.grasp_offset = np.array([0.0, 0.0, z - centre[2]])

    def _move(self, goal: np.ndarray, gripper: float, speed: float = SPEED) -> np.ndarray:
        delta = (goal - self.env.ee_pose()[:3]) / MAX_POS_STEP
        n = np.linalg.norm(delta)
        if n > speed:
            delta *= speed / n
        rot = np.clip(_axis_angle(self._rot_err()) / MAX_ROT_STEP, -0.5, 0.5)
        return np.concatenate([delta, rot, [gripper]])

    def _rot_err(self) -> np.ndarray:
        """World-frame rotation from the current gripper orientation to the goal."""
        return self.rot_goal @ quat_to_mat(self.env.ee_pose()[3:]).T

    def _near(self, goal: np.ndarray, tol: float) -> bool:
        return bool(np.linalg.norm(goal - self.env.ee_pose()[:3]) < tol)

    def _grasp_point(self) -> np.ndarray:
        return self.env.object_poses()[self.obj][:3] + self.grasp_offset

    def act(self, obs=None) -> np.ndarray:
        self.timer += 1
        if self.phase <= 1:
            grasp = self._grasp_point()
            above = grasp + np.array([0.0, 0.0, 0.10])
            if self.phase == 0:  # above the object
                aligned = np.linalg.norm(_axis_angle(self._rot_err())) < 0.08
                if (self._near(above, 0.01) and aligned) or self.timer > 80:
                    self.phase, self.timer = 1, 0
                return self._move(above, OPEN)
            if self._near(grasp, 0.008) or self.timer > 40:  # descend
                self.phase, self.timer, self.grasp = 2, 0, grasp
            return self._move(grasp, OPEN, 0.6)
        if self.phase == 2:  # close
            if self.timer > 12:
                self.phase, self.timer = 3, 0
            return self._move(self.grasp, CLOSE)
        lift = self.grasp[2] + self.LIFT
        tpos = self.env.object_poses()[self.target][:3]
        obj = self.env.object_poses()[self.obj][:3]
        if self.phase == 3:  # lift straight up
            goal = np.array([*self.env.ee_pose()[:2], lift])
            if self.env.ee_pose()[2] > lift - 0.03 or self.timer > 40:
                lifted = obj[2] > self.grasp[2] - self.grasp_offset[2] + 0.05
                if not lifted and self.tries < 2:  # missed: open and try again
                    self.tries += 1
                    self.phase, self.timer = 0, 0
                    return self._move(goal, OPEN)
                self.phase, self.timer = 4, 0
                self.held = self.env.ee_pose()[:3] - obj  # grip offset, fixed from here
            return self._move(goal, CLOSE)
        held = self.held
        over = np.array([tpos[0] + held[0], tpos[1] + held[1], max(lift, tpos[2] + 0.25)])
        if self.phase == 4:  # carry over the target
            if np.linalg.norm(over[:2] - self.env.ee_pose()[:2]) < 0.01 or self.timer > 100:
                self.phase, self.timer = 5, 0
            return self._move(over, CLOSE)
        drop = over.copy()
        drop[2] = tpos[2] + (0.16 if self.pred == "in" else 0.07) + held[2]
        if self.phase == 5:  # lower
            if self._near(drop, 0.01) or self.timer > 40:
                self.phase, self.timer = 6, 0
            return self._move(drop, CLOSE, 0.6)
        if self.phase == 6:  # release
            if self.timer > 10:
                self.phase, self.timer = 7, 0
            return self._move(drop, OPEN)
        return self._move(drop + np.array([0.0, 0.0, 0.1]), OPEN)


def expert_for(env) -> PickPlaceExpert:
    return PickPlaceExpert(env)
