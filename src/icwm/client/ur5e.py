"""UR5e kinematics: standard Denavit-Hartenberg forward kinematics and the workspace box.

The paper samples probing targets inside "the robot's reachable workspace bounding box";
for the UR5e that box comes from forward kinematics over the joint limits, in the base
frame (so it does not depend on where the cameras are). Parameters are Universal Robots'
published DH table for the UR5e (metres, radians); joint limits as in the UR5e user manual
and the ROS description: +-360 deg for every joint except the elbow, +-180 deg.

Each DH link is  T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i);  the end-effector (tool
flange) pose is  T_0^6 = T_1 ... T_6,  plus an optional tool offset along the flange z.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from icwm.geometry import rpy_from_rot

HALF_PI = math.pi / 2


@dataclasses.dataclass(frozen=True)
class DHRobot:
    """A serial arm in standard DH form. Arrays are per joint, base to flange."""

    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...]
    lower: tuple[float, ...]  # joint limits, radians
    upper: tuple[float, ...]
    name: str = "arm"

    def __post_init__(self) -> None:
        n = len(self.d)
        if not all(len(x) == n for x in (self.a, self.alpha, self.lower, self.upper)):
            raise ValueError("DH parameters and joint limits must all have one entry per joint")
        if any(lo > hi for lo, hi in zip(self.lower, self.upper, strict=True)):
            raise ValueError(f"joint limits need lower <= upper: {self.lower}, {self.upper}")

    @property
    def dof(self) -> int:
        return len(self.d)

    def forward(self, q: np.ndarray, tool_z: float = 0.0) -> np.ndarray:
        """q: [..., dof] joint angles -> [..., 4, 4] flange (plus tool offset) poses."""
        q = np.asarray(q, np.float64)
        if q.shape[-1] != self.dof:
            raise ValueError(f"q must be [..., {self.dof}], got {q.shape}")
        pose = np.broadcast_to(np.eye(4), (*q.shape[:-1], 4, 4)).copy()
        for i in range(self.dof):
            pose = pose @ _dh_link(q[..., i], self.d[i], self.a[i], self.alpha[i])
        if tool_z:
            pose[..., :3, 3] += tool_z * pose[..., :3, 2]
        return pose

    def within_limits(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, np.float64)
        return ((q >= np.array(self.lower)) & (q <= np.array(self.upper))).all(-1)


def _dh_link(theta: np.ndarray, d: float, a: float, alpha: float) -> np.ndarray:
    """[..., 4, 4] = Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    t = np.zeros((*np.shape(theta), 4, 4))
    t[..., 0, 0], t[..., 0, 1], t[..., 0, 2], t[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    t[..., 1, 0], t[..., 1, 1], t[..., 1, 2], t[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    t[..., 2, 1], t[..., 2, 2], t[..., 2, 3] = sa, ca, d
    t[..., 3, 3] = 1.0
    return t


TWO_PI = 2 * math.pi
UR5E = DHRobot(
    d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
    a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
    alpha=(HALF_PI, 0.0, 0.0, HALF_PI, -HALF_PI, 0.0),
    lower=(-TWO_PI, -TWO_PI, -math.pi, -TWO_PI, -TWO_PI, -TWO_PI),
    upper=(TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI),
    name="ur5e",
)


def forward_kinematics(q: np.ndarray, robot: DHRobot = UR5E, tool_z: float = 0.0) -> np.ndarray:
    """[..., 6] joint angles -> [..., 3] flange (or tool) position in the base frame."""
    return robot.forward(q, tool_z)[..., :3, 3]


def ee_pose(q: np.ndarray, robot: DHRobot = UR5E, tool_z: float = 0.0) -> np.ndarray:
    """[..., 6] joints -> [..., 6] position and roll-pitch-yaw, the probing pose format."""
    t = robot.forward(q, tool_z)
    return np.concatenate([t[..., :3, 3], rpy_from_rot(t[..., :3, :3])], -1)


def workspace_box(
    robot: DHRobot = UR5E,
    n_samples: int = 50_000,
    seed: int = 0,
    clip_box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None,
    tool_z: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(lo [3], hi [3]) metres: the bounding box of flange positions reached by joint
    configurations sampled uniformly within the limits, intersected with ``clip_box``
    (e.g. the table-top region where probing is safe). Sampling under-estimates the true
    box slightly; with 50k samples the UR5e's box is within about 2 cm of its extent."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.lower, robot.upper, size=(n_samples, robot.dof))
    pts = forward_kinematics(q, robot, tool_z)
    lo, hi = pts.min(0), pts.max(0)
    if clip_box is not None:
        c_lo, c_hi = (np.asarray(b, np.float64) for b in clip_box)
        if c_lo.shape != (3,) or c_hi.shape != (3,) or not (c_lo <= c_hi).all():
            raise ValueError(f"clip_box must be ((x, y, z) lo, (x, y, z) hi), got {clip_box}")
        lo, hi = np.maximum(lo, c_lo), np.minimum(hi, c_hi)
        if not (lo <= hi).all():
            raise ValueError(
                f"clip_box {clip_box} does not overlap the reachable box "
                f"{pts.min(0).round(3)} .. {pts.max(0).round(3)}"
            )
    return lo, hi
