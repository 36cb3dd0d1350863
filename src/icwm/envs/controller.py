"""End-effector delta control: damped-least-squares IK on the MuJoCo Jacobian feeding
joint position servos (the arm bodies are gravity compensated).

The controller keeps a target pose of the *nominal* TCP (site ``tcp_nominal``: where the
TCP would be without a flange spacer, i.e. what the robot believes). Each action moves
that target by a bounded delta in the base frame; the IK then solves for the joint
targets starting from the previous solution, so the servos get a smooth set-point.
Accumulating on the target (not the measured pose) makes a commanded step a step, even
while the servos lag by a millimetre; the target is clamped to the workspace box and to
a small lead over the measured pose, so it cannot wind up when the arm is blocked.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from icwm.envs.scene import ARM_JOINTS, FINGER_CLOSED, FINGER_OPEN
from icwm.geometry import rot_from_rotvec


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    max_pos_step: float = 0.05  # metres per action at |a| = 1
    max_rot_step: float = 0.5  # radians per action at |a| = 1
    max_lead: float = 0.06  # how far the target may run ahead of the measured TCP (m)
    max_tilt: float = 1.0  # max angle (rad) between the tool axis and straight down
    ik_iters: int = 2  # warm-started from the last solution: the step is small
    ik_damping: float = 0.03
    rot_weight: float = 0.3  # metres of error per radian in the IK objective


# MuJoCo's own conversions for the simulator's loop (the recorded data depend on them bit
# for bit); ``icwm.geometry`` has the numpy set the client shares, equal to rounding.
def rotvec_from_rot(r: np.ndarray) -> np.ndarray:
    """Matrix [3, 3] -> rotation vector [3] (axis * angle, angle in [0, pi])."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(r).ravel())
    w = np.empty(3)
    mujoco.mju_quat2Vel(w, quat, 1.0)
    return w


def quat_from_rot(r: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r).ravel())
    return q


def rot_from_quat(q: np.ndarray) -> np.ndarray:
    r = np.empty(9)
    mujoco.mju_quat2Mat(r, np.asarray(q, dtype=np.float64))
    return r.reshape(3, 3)


class IKController:
    """Owns the controller state: target pose (world, nominal TCP), joint set-points and
    the gripper command. ``state()`` / ``set_state()`` round-trip it for exact replay."""

    STATE_SIZE = 3 + 9 + 6 + 1  # target pos, target rotation, joint set-points, gripper

    def __init__(self, model: mujoco.MjModel, cfg: ControllerConfig = ControllerConfig()):
        self.model, self.cfg = model, cfg
        self._scratch = mujoco.MjData(model)
        self.site = model.site("tcp_nominal").id
        self.qadr = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.dadr = np.array([model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self.lo = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS], 0].copy()
        self.hi = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS], 1].copy()
        self.box_lo = np.full(3, -np.inf)  # world-frame clamp of the target (set by env)
        self.box_hi = np.full(3, np.inf)
        self.target_pos = np.zeros(3)
        self.target_rot = np.eye(3)
        self.q_des = np.zeros(6)
        self.gripper = -1.0

    # -- kinematics -------------------------------------------------------------------
    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nominal-TCP (pos [3], rot [3, 3]) in the world for arm joints q [6]."""
        d = self._scratch
        d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.site].copy(), d.site_xmat[self.site].reshape(3, 3).copy()

    def solve(self, q0: np.ndarray, pos: np.ndarray, rot: np.ndarray, iters: int) -> np.ndarray:
        """Damped least squares from q0 toward the pose (pos, rot); joint limits clamp."""
        m, d, cfg = self.model, self._scratch, self.cfg
        q = q0.copy()
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(iters):
            cur_pos, cur_rot = self.fk(q)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jp, jr, self.site)
            err = np.concatenate([pos - cur_pos, cfg.rot_weight * rotvec_from_rot(rot @ cur_rot.T)])
            jac = np.concatenate([jp[:, self.dadr], cfg.rot_weight * jr[:, self.dadr]])
            lam2 = cfg.ik_damping**2
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), err)
            q = np.clip(q + dq, self.lo, self.hi)
            if np.linalg.norm(err) < 1e-5:
                break
        return q

    # -- control ----------------------------------------------------------------------
    def reset(self, q: np.ndarray) -> None:
        self.q_des = np.asarray(q, dtype=np.float64).copy()
        self.target_pos, self.target_rot = self.fk(self.q_des)
        self.gripper = -1.0

    def apply(self, action: np.ndarray, measured_pos: np.ndarray) -> None:
        """Move the target by a validated action [7] in [-1, 1]; solve the IK."""
        cfg = self.cfg
        pos = self.target_pos + cfg.max_pos_step * action[:3]
        lead = pos - measured_pos
        n = np.linalg.norm(lead)
        if n > cfg.max_lead:
            pos = measured_pos + lead * (cfg.max_lead / n)
        self.target_pos = np.clip(pos, self.box_lo, self.box_hi)
        rot = rot_from_rotvec(cfg.max_rot_step * action[3:6]) @ self.target_rot
        # Keep the tool within max_tilt of pointing down (its +z axis is world +z up).
        if rot[2, 2] >= np.cos(cfg.max_tilt):
            self.target_rot = rot
        self.gripper = float(action[6])
        self.q_des = self.solve(self.q_des, self.target_pos, self.target_rot, cfg.ik_iters)

    def ctrl(self) -> np.ndarray:
        """Actuator set-points [8]: six joints, then both fingers."""
        # -1 opens fully; +1 drives past closed so the position servo squeezes (force-limited).
        open_frac = (1.0 - self.gripper) / 2.0
        finger = FINGER_CLOSED - 0.016 + open_frac * (FINGER_OPEN - FINGER_CLOSED + 0.016)
        return np.concatenate([self.q_des, [finger, finger]])

    def state(self) -> np.ndarray:
        return np.concatenate(
            [self.target_pos, self.target_rot.ravel(), self.q_des, [self.gripper]]
        )

    def set_state(self, s: np.ndarray) -> None:
        self.target_pos = s[0:3].copy()
        self.target_rot = s[3:12].reshape(3, 3).copy()
        self.q_des = s[12:18].copy()
        self.gripper = float(s[18])
