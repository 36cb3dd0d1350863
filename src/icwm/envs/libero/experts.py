"""Scripted pick-and-place experts for ``libero_object`` and ``libero_spatial``.

They read privileged poses (``env.object_poses()``, ``env.ee_pose()``, base frame) and
the task's BDDL goal (``(In obj region)`` / ``(On obj target)``), and emit LIBERO OSC_POSE
delta actions: a P-controller toward way-points, orientation held at the start pose.
``act(obs)`` returns the next action [7]. Bowls (libero_spatial) are taken by the rim:
the fingers straddle the wall, closing along its normal, at the rim point whose approach
clears every collision geom (drawer walls, neighbours, the bowl's own far rim when it is
tilted) and lies nearest the robot (see ``_plan_rim``). The grasp is planned again once a
falling object comes to rest and after a missed grasp; on the way to the target the
expert follows the object as it sits in the grip.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icwm.envs.libero.env import MAX_POS_STEP, MAX_ROT_STEP, _axis_angle
from icwm.geometry import rot_from_quat, rot_from_rotvec

SPEED = 1.0  # max fraction of the full action per step
RIM_DEPTH = 0.016  # bowls: grasp this far below the rim (the hand stays above the wall)
APPROACH_SWEEP = (0.0, 0.02, 0.04, 0.06, 0.08, 0.10)  # descent checked for collisions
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

    # Carry at least LIFT above the grasp point (metres; tall objects hang low) and CARRY
    # above the target. Bowls are short, and some start high (a drawer, a cabinet top),
    # where 20 cm more is out of reach far out.
    LIFT, BOWL_LIFT, CARRY = 0.20, 0.10, 0.25

    def __init__(self, env) -> None:
        self.env = env
        self.pred, self.obj, self.target = goal_of(env)
        self.is_bowl = "bowl" in self.obj
        self.reset()

    def reset(self) -> None:
        self.phase, self.timer, self.tries = 0, 0, 0
        self.rot0 = rot_from_quat(self.env.ee_pose()[3:])
        self.grasp, self.held = None, None
        d, m = self.env._sim.data, self.env._sim.model
        fingers = [
            d.xpos[m.body_name2id(n)] for n in ("gripper0_leftfinger", "gripper0_rightfinger")
        ]
        axis = np.array([*(fingers[0] - fingers[1])[:2], 0.0])
        self.axis0 = axis / np.linalg.norm(axis)  # the fingers' closing axis at rot0
        if self.is_bowl:
            self._gripper_pts = _gripper_points(self.env)  # open, as after every reset
        self._last_obj = self.env.object_poses()[self.obj][:3]
        self._settling = False
        self._plan_grasp()

    def _plan_grasp(self) -> None:
        """Grasp offset and yaw from the object's geometry (world-frame boxes of its
        geoms): close across the narrowest horizontal extent; bowls by the rim."""
        if self.is_bowl and self._plan_rim():
            return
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
        close_axis = self.axis0
        xy = pts[:, :2] - pts[:, :2].mean(0)
        evals, evecs = np.linalg.eigh(xy.T @ xy)
        minor = np.array([*evecs[:, 0], 0.0])
        dyaw = 0.0
        if evals[1] > 1.5 * evals[0]:  # elongated: align the fingers
            dyaw = _yaw_between(close_axis, minor)
        self.rot_goal = rot_from_rotvec([0.0, 0.0, dyaw]) @ self.rot0
        zmin, ztop = pts[:, 2].min(), pts[:, 2].max()
        z = max(zmin + 0.012, min(centre[2], ztop - 0.025))
        self.grasp_offset = np.array([0.0, 0.0, z - centre[2]])

    def _plan_rim(self) -> bool:
        """Bowls: the fingers straddle the wall, closing along its normal. A candidate
        per wall box of the bowl's collision geoms, as they lie now (a tilted bowl is
        taken where its rim really is): RIM_DEPTH below the box's upper edge. The open
        gripper, yawed to close along the wall normal and swept down from the approach
        height, must clear every collision geom (drawer walls, neighbours, the table and
        the bowl itself: the wall passes between the fingers, the far rim of a tilted
        bowl does not); among the clear ones the nearest the robot base wins (far rims are
        out of reach with the tool pointing down), then the most upright wall. False
        when the object has no wall boxes (then it is grasped like any other)."""
        env = self.env
        centre = env.object_poses()[self.obj][:3]
        cen, rot, half = _boxes(env, _collision_geoms(env._sim.model, [env._bodies[self.obj]]))
        obstacles = _obstacle_boxes(env, near=centre[:2])
        best = None
        for c, r, h in zip(cen, rot, half, strict=True):
            normal, along = r[:, np.argmin(h)], r[:, np.argmax(h)]
            up = along * np.sign(along[2])
            if up[2] < 0.3 or np.linalg.norm(normal[:2]) < 0.5:
                continue  # the bottom, or a wall lying nearly flat
            grasp = c + h.max() * up - up * (RIM_DEPTH / up[2])
            dyaw = _yaw_between(self.axis0, np.array([*normal[:2], 0.0]))
            goal = rot_from_rotvec([0.0, 0.0, dyaw]) @ self.rot0
            sweep = np.concatenate(
                [self._gripper_pts @ goal.T + grasp + [0.0, 0.0, dz] for dz in APPROACH_SWEEP]
            )
            hits = _count_inside(sweep, obstacles)
            cost = hits + np.linalg.norm(grasp[:2]) + 0.02 * abs(dyaw) + 0.1 * (1 - up[2])
            if best is None or cost < best[0]:
                best = (cost, grasp - centre, goal, hits)
        if best is None:
            return False
        _, self.grasp_offset, self.rot_goal, self.rim_hits = best
        return True

    def _move(self, goal: np.ndarray, gripper: float, speed: float = SPEED) -> np.ndarray:
        delta = (goal - self.env.ee_pose()[:3]) / MAX_POS_STEP
        n = np.linalg.norm(delta)
        if n > speed:
            delta *= speed / n
        rot = np.clip(_axis_angle(self._rot_err()) / MAX_ROT_STEP, -0.5, 0.5)
        return np.concatenate([delta, rot, [gripper]])

    def _rot_err(self) -> np.ndarray:
        """World-frame rotation from the current gripper orientation to the goal."""
        return self.rot_goal @ rot_from_quat(self.env.ee_pose()[3:]).T

    def _near(self, goal: np.ndarray, tol: float) -> bool:
        return bool(np.linalg.norm(goal - self.env.ee_pose()[:3]) < tol)

    def _grasp_point(self) -> np.ndarray:
        return self.env.object_poses()[self.obj][:3] + self.grasp_offset

    def act(self, obs=None) -> np.ndarray:
        self.timer += 1
        if self.phase <= 1:
            grasp = self._grasp_point()
            above = grasp + np.array([0.0, 0.0, 0.10])
            if self.phase == 0:  # above the object (re-planned once it comes to rest)
                obj = self.env.object_poses()[self.obj][:3]
                moving = np.linalg.norm(obj - self._last_obj) > 0.001
                self._last_obj = obj
                if self._settling and not moving:
                    self._plan_grasp()
                    grasp = self._grasp_point()
                    above = grasp + np.array([0.0, 0.0, 0.10])
                self._settling = moving
                if moving:
                    self.timer = min(self.timer, 40)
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
        tpos = self.env.object_poses()[self.target][:3]
        rise = self.BOWL_LIFT if self.is_bowl else self.LIFT
        lift = max(self.grasp[2] + rise, tpos[2] + self.CARRY)
        obj = self.env.object_poses()[self.obj][:3]
        if self.phase == 3:  # lift straight up
            goal = np.array([*self.grasp[:2], lift])
            if self.env.ee_pose()[2] > lift - 0.03 or self.timer > 40:
                lifted = obj[2] > self.grasp[2] - self.grasp_offset[2] + 0.05
                if not lifted and self.tries < 2:  # missed: open and try again
                    self.tries += 1
                    self.phase, self.timer = 0, 0
                    self._plan_grasp()  # the object may have moved or tipped
                    return self._move(goal, OPEN)
                self.phase, self.timer = 4, 0
                self.held = self.env.ee_pose()[:3] - obj  # grip offset, fixed from here
            return self._move(goal, CLOSE)
        if self.phase in (4, 5):  # the object may slip or swing in the grip: follow it
            self.held = self.env.ee_pose()[:3] - obj
        held = self.held
        over = np.array([tpos[0] + held[0], tpos[1] + held[1], lift])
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


def _yaw_between(a: np.ndarray, b: np.ndarray) -> float:
    """Yaw (radians, in [-pi/2, pi/2)) that turns horizontal axis ``a`` onto the line
    of ``b`` (the gripper is symmetric: either direction of ``b`` will do)."""
    yaw = np.arctan2(np.cross(a, b)[2], a @ b)
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


def _collision_geoms(model, bodies) -> np.ndarray:
    m = model._model if hasattr(model, "_model") else model
    coll = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
    return np.nonzero(coll & np.isin(m.geom_bodyid, list(bodies)))[0]


def _boxes(env, geoms) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented boxes of ``geoms`` in the base frame: centres [G, 3], rotations
    [G, 3, 3] (geom to base), half sizes [G, 3] (MuJoCo's per-geom local AABB)."""
    m, d = env._sim.model, env._sim.data
    rot = d.geom_xmat[geoms].reshape(-1, 3, 3)
    aabb = m.geom_aabb[geoms]
    centre = d.geom_xpos[geoms] + np.einsum("gij,gj->gi", rot, aabb[:, :3]) - env._base
    return centre, rot, aabb[:, 3:]


def _obstacle_boxes(env, near=None, radius: float = 0.35):
    """Collision boxes of everything but the robot and the world body; with ``near``
    (base-frame xy) only those within ``radius`` of it."""
    m = env._sim.model
    names = [m.body_id2name(b) for b in range(len(m.body_parentid))]
    robot = ("robot0_", "gripper0_", "mount0_")
    keep = [b for b, n in enumerate(names) if b and not n.startswith(robot)]
    centre, rot, half = _boxes(env, _collision_geoms(m, keep))
    if near is not None:
        sel = np.linalg.norm(centre[:, :2] - near, axis=1) < radius + np.linalg.norm(half, axis=1)
        centre, rot, half = centre[sel], rot[sel], half[sel]
    return centre, rot, half


def _count_inside(pts: np.ndarray, boxes, margin: float = 0.003) -> int:
    centre, rot, half = boxes
    n = 0
    for c, r, h in zip(centre, rot, half, strict=True):
        local = np.abs((pts - c) @ r)
        n += int(np.all(local <= h + margin, axis=1).sum())
    return n


def _gripper_points(env, k: int = 4) -> np.ndarray:
    """[P, 3] points filling the open gripper's collision geoms (hand, fingers, pads), in
    the end-effector site frame: small meshes (the fingers, which taper) by their
    vertices and the midpoints of vertex pairs (inside the convex hull), the rest by a
    k^3 grid over their oriented box."""
    m, d = env._sim.model, env._sim.data
    mj = m._model
    names = [m.body_id2name(b) for b in range(len(m.body_parentid))]
    bodies = [b for b, n in enumerate(names) if n.startswith("gripper0_")]
    geoms = _collision_geoms(m, bodies)
    centre, rot, half = _boxes(env, geoms)
    grid = np.stack(np.meshgrid(*[np.linspace(-1, 1, k)] * 3), -1).reshape(-1, 3)
    pts = []
    for g, c, r, h in zip(geoms, centre, rot, half, strict=True):
        mesh = mj.geom_dataid[g]
        if mj.geom_type[g] == 7 and mesh >= 0 and mj.mesh_vertnum[mesh] <= 40:
            adr, n = mj.mesh_vertadr[mesh], mj.mesh_vertnum[mesh]
            v = mj.mesh_vert[adr : adr + n].astype(np.float64)
            v = np.concatenate([v, ((v[:, None] + v[None]) / 2).reshape(-1, 3)])
            pts.append(d.geom_xpos[g] - env._base + v @ d.geom_xmat[g].reshape(3, 3).T)
        else:
            pts.append(c + (grid * h) @ r.T)
    site_rot = d.site_xmat[env._eef].reshape(3, 3)
    return (np.concatenate(pts) - env.ee_pose()[:3]) @ site_rot


def expert_for(env) -> PickPlaceExpert:
    return PickPlaceExpert(env)


def run_expert_episode(env, init_state: int | np.ndarray) -> dict[str, Any]:
    """One scripted-expert rollout from a fixed init state; arrays are *before* each step:
    states [L, S], actions [L, 7], proprio [L, 8]; plus success."""
    obs, _ = env.reset(init_state=init_state)
    expert = expert_for(env)
    states, actions, proprio, success = [], [], [], False
    for _ in range(env.max_steps):
        states.append(env.get_state())
        proprio.append(obs["proprio"])
        actions.append(np.asarray(expert.act(obs), np.float64))
        obs, _, success, truncated, _ = env.step(actions[-1])
        if success or truncated:
            break
    return {
        "states": np.array(states),
        "actions": np.array(actions, np.float32),
        "proprio": np.array(proprio, np.float32),
        "success": bool(success),
    }
