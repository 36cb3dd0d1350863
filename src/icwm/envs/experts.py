"""Scripted experts: closed-loop state machines on privileged simulator state.

They read object poses and the *true* TCP (so they also succeed with an unknown flange
spacer) and emit actions in the env's 7-D layout. ``expert_for(env)`` picks the one for
the task's family; ``act(env)`` returns the next action [7].
"""

from __future__ import annotations

import numpy as np

from icwm.envs.scene import OBJECTS

SPEED = 0.7  # fraction of the max step the experts move at (smooth, reproducible demos)


def _spec(name: str):
    return next(o for o in OBJECTS if o.name == name)


def _yaw_of(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _wrap(a: float, period: float) -> float:
    """a wrapped into [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


class _Expert:
    def __init__(self, env) -> None:
        self.env = env
        self.spec = env.spec
        self.reset()

    def reset(self) -> None:
        self.phase = 0
        self.timer = 0

    # helpers ------------------------------------------------------------------------
    def _move(self, goal: np.ndarray, gripper: float, yaw: float | None = None) -> np.ndarray:
        """Action moving the true TCP toward ``goal`` (base frame) at <= SPEED."""
        env = self.env
        delta = (goal - env.tcp_pos()) / env.cfg.controller.max_pos_step
        n = np.linalg.norm(delta)
        if n > SPEED:
            delta *= SPEED / n
        rot = np.zeros(3)
        rpy = env.proprio()[3:6]
        # Hold roll/pitch at zero (gripper pointing down) and steer yaw.
        rot[:2] = -rpy[:2] / env.cfg.controller.max_rot_step
        if yaw is not None:
            rot[2] = _wrap(yaw - rpy[2], 2 * np.pi) / env.cfg.controller.max_rot_step
        rot = np.clip(rot, -SPEED, SPEED)
        return np.concatenate([delta, rot, [gripper]])

    def _near(self, goal: np.ndarray, tol: float = 0.01) -> bool:
        return bool(np.linalg.norm(goal - self.env.tcp_pos()) < tol)

    def _obj(self, name: str) -> np.ndarray:
        return self.env.object_poses()[name]

    def act(self, obs_or_env=None) -> np.ndarray:
        raise NotImplementedError


class ReachExpert(_Expert):
    def act(self, obs_or_env=None) -> np.ndarray:
        o = _spec(self.spec.obj)
        pose = self._obj(o.name)
        goal = pose[:3] + np.array([0.0, 0.0, o.half_height + 0.06])
        return self._move(goal, -1.0)


class PickPlaceExpert(_Expert):
    """Above the object -> down -> close -> lift -> over the receptacle -> lower -> open."""

    LIFT_Z = 0.16
    # Per-axis cap while holding the object over the table: at full expert speed the
    # start of the carry can shear it out of the pads (20 % of episodes, 70 % arm).
    CARRY_SPEED = 0.35

    def _carry(self, goal: np.ndarray) -> np.ndarray:
        a = self._move(goal, 1.0)
        a[:3] = np.clip(a[:3], -self.CARRY_SPEED, self.CARRY_SPEED)
        return a

    def act(self, obs_or_env=None) -> np.ndarray:
        o, rec = _spec(self.spec.obj), _spec(self.spec.target)
        pose = self._obj(o.name)
        obj_pos = pose[:3]
        yaw = None
        if o.kind == "block":  # fingers square to the block's faces
            cur = self.env.proprio()[5]
            yaw = cur + _wrap(_yaw_of(pose[3:]) - cur, np.pi / 2)
        rec_pos = self._obj(rec.name)[:3]
        grasp = obj_pos + np.array([0.0, 0.0, 0.004])
        above = np.array([obj_pos[0], obj_pos[1], self.LIFT_Z])
        self.timer += 1
        if self.phase == 0:  # above the object, open
            a = self._move(above, -1.0, yaw)
            if np.linalg.norm(above[:2] - self.env.tcp_pos()[:2]) < 0.006:
                self.phase, self.timer = 1, 0
            return a
        if self.phase == 1:  # descend
            a = self._move(grasp, -1.0, yaw)
            if self._near(grasp, 0.006) or self.timer > 40:
                self.phase, self.timer = 2, 0
            return a
        if self.phase == 2:  # close
            if self.timer > 8:
                self.phase, self.timer = 3, 0
            return self._move(grasp, 1.0, yaw)
        top = rec_pos[2] + rec.half_height + o.half_height
        over = np.array([rec_pos[0], rec_pos[1], self.LIFT_Z])
        if self.phase == 3:  # lift
            goal = np.array([*self.env.tcp_pos()[:2], self.LIFT_Z])
            if self.env.tcp_pos()[2] > self.LIFT_Z - 0.03:
                self.phase, self.timer = 4, 0
            return self._move(goal, 1.0)
        if self.phase == 4:  # carry
            if np.linalg.norm(over[:2] - self.env.tcp_pos()[:2]) < 0.008:
                self.phase, self.timer = 5, 0
            return self._carry(over)
        if self.phase == 5:  # lower
            place = np.array([rec_pos[0], rec_pos[1], top + 0.004])
            if self._near(place, 0.008) or self.timer > 30:
                self.phase, self.timer = 6, 0
            return self._carry(place)
        if self.phase == 6:  # release
            if self.timer > 6:
                self.phase, self.timer = 7, 0
            return self._move(self.env.tcp_pos(), -1.0)
        goal = np.array([*self.env.tcp_pos()[:2], self.LIFT_Z])
        return self._move(goal, -1.0)


class PushExpert(_Expert):
    """Closed fingers behind the object, pushed along the line to the zone centre (the
    line is re-planned from the object's current pose every step). If the object drifts
    off the line, stalls or gets ahead of the gripper: lift straight up, travel above
    everything to behind the object on the new line, descend and push again."""

    PUSH_Z = 0.022
    SAFE_Z = 0.1
    PUSH_SPEED = 0.3  # per-axis cap while pushing: fast pushes tip the block over

    def reset(self) -> None:
        super().reset()
        self.last_obj = np.zeros(2)

    def act(self, obs_or_env=None) -> np.ndarray:
        o = _spec(self.spec.obj)
        obj = self._obj(o.name)[:3]
        zone = self._obj(self.spec.target)[:3]
        to_zone = zone[:2] - obj[:2]
        dist = np.linalg.norm(to_zone)
        d = to_zone / max(dist, 1e-6)
        back = o.footprint + 0.02
        pre = np.array([*(obj[:2] - d * back), self.PUSH_Z])
        tcp = self.env.tcp_pos()
        # Fingers across the push direction: the closing axis (tool y) along d.
        yaw = float(np.arctan2(d[1], d[0])) - np.pi / 2
        yaw = self.env.proprio()[5] + _wrap(yaw - self.env.proprio()[5], np.pi)
        rel = tcp[:2] - obj[:2]
        lateral = abs(rel[0] * d[1] - rel[1] * d[0])
        behind = -(rel @ d)
        self.timer += 1
        if self.phase == 3:  # retreat straight up (never sweep sideways near the table)
            if tcp[2] > self.SAFE_Z - 0.015:
                self.phase = 0
            else:
                return self._move(np.array([tcp[0], tcp[1], self.SAFE_Z]), 1.0, yaw)
        if self.phase == 0:  # above the pre-push point, at a height that clears everything
            goal = np.array([pre[0], pre[1], self.SAFE_Z])
            if np.linalg.norm(goal[:2] - tcp[:2]) < 0.01:
                self.phase, self.timer = 1, 0
            return self._move(goal, 1.0, yaw)
        if self.phase == 1:  # descend behind the object
            # Landed on something (the block pushed onto the plate, say): push from here.
            if self._near(pre, 0.01) or self.timer > 15:
                self.phase, self.timer = 2, 1
                self.last_obj = obj[:2].copy()
            # Come down vertically: off the pre point's column, go back above it first.
            if np.linalg.norm(pre[:2] - tcp[:2]) > 0.02 and tcp[2] < self.SAFE_Z - 0.02:
                self.phase = 3
                return self._move(np.array([tcp[0], tcp[1], self.SAFE_Z]), 1.0, yaw)
            return self._move(pre, 1.0, yaw)
        # push: aim a little past the object's centre along d, correct the lateral drift;
        # if the object stops moving (wedged under a finger), back off and start again.
        if self.timer % 10 == 0:
            stalled = np.linalg.norm(obj[:2] - self.last_obj) < 0.002
            self.last_obj = obj[:2].copy()
        else:
            stalled = False
        if lateral > 0.02 or behind < 0.0 or stalled:
            self.phase = 3
            return self._move(np.array([tcp[0], tcp[1], self.SAFE_Z]), 1.0, yaw)
        target = obj[:2] - d * (back - 0.035)
        goal = np.array([*target, self.PUSH_Z])
        a = self._move(goal, 1.0, yaw)
        a[:3] = np.clip(a[:3], -self.PUSH_SPEED, self.PUSH_SPEED)
        return a


EXPERTS = {"reach": ReachExpert, "push": PushExpert, "pick_place": PickPlaceExpert}


def expert_for(env) -> _Expert:
    """The scripted expert for ``env``'s task family (privileged state)."""
    return EXPERTS[env.spec.family](env)


def run_expert_episode(env, seed: int) -> tuple[bool, int]:
    """One scripted-expert episode from ``reset(seed)`` -> (success, control steps taken)."""
    env.reset(seed=seed)
    expert = expert_for(env)
    expert.reset()
    info = {"success": False}
    for _ in range(env.max_steps):
        _, _, terminated, truncated, info = env.step(expert.act(env))
        if terminated or truncated:
            break
    return bool(info["success"]), env.steps
