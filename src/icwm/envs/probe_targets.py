"""Probe targets, numpy only: shared by the simulators' probing (``icwm.envs.probing``) and
the robot-side client (``icwm.client.robot``), so deployment clips move like training's.

A probe target's orientation is the robot's *home* orientation (its start pose, gripper
pointing down) composed with a small offset in the tool frame: a tilt of the tool axis
(the end-effector frame's local z axis, on every backend) by at most ``ORIENT_TILT``
radians in a uniformly drawn direction, then a turn about the tool axis of at most
``ORIENT_YAW``. So the tool axis of every target lies within ``strategy_tilt(strategy)``
of home's, whatever the absolute orientation of home is (identity on the tabletop, a
half turn about a horizontal axis on LIBERO's Panda). Strategies: ``random`` (position
and orientation), ``xy`` / ``z`` (those position axes, orientation home's), ``r``
(orientation only).

Rotations are [3, 3] matrices, quaternions wxyz, roll-pitch-yaw extrinsic x-y-z
(R = Rz Ry Rx).
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

ProbeStrategy = Literal["random", "xy", "z", "r"]  # see the module docstring
PROBE_STRATEGIES: tuple[str, ...] = get_args(ProbeStrategy)
ORIENT_TILT = 0.35  # max angle (rad) between a target's tool axis and home's
ORIENT_YAW = 0.8  # max turn (rad) about the tool axis


def check_strategy(strategy: str) -> None:
    if strategy not in PROBE_STRATEGIES:
        raise ValueError(
            f"unknown probe strategy {strategy!r}; valid: {', '.join(PROBE_STRATEGIES)}"
        )


def strategy_tilt(strategy: str) -> float:
    """How far (rad) a strategy's targets may tilt the tool axis away from home's."""
    check_strategy(strategy)
    return ORIENT_TILT if strategy in ("random", "r") else 0.0


def moves_position(strategy: str) -> tuple[bool, bool, bool]:
    """Which of x, y, z a strategy samples (the others keep the current value)."""
    check_strategy(strategy)
    return {
        "random": (True, True, True),
        "xy": (True, True, False),
        "z": (False, False, True),
        "r": (False, False, False),
    }[strategy]


# -- rotation helpers ----------------------------------------------------------------------
def rot_from_rotvec(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector [3] -> rotation [3, 3]."""
    w = np.asarray(w, np.float64)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def rotvec_from_rot(r: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] -> rotation vector [3] (axis * angle, angle in [0, pi])."""
    angle = np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return 0.5 * axis  # small-angle limit
    if np.pi - angle < 1e-6:  # axis from the symmetric part: r = 2 a a^T - I
        a = np.sqrt(np.clip((np.diag(r) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(a))
        a = (r[i] + np.eye(3)[i]) / (2 * a[i])
        return a / np.linalg.norm(a) * angle
    return axis / (2 * np.sin(angle)) * angle


def rot_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw [3] -> rotation [3, 3] = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, cp, cy = np.cos(rpy)
    sr, sp, sy = np.sin(rpy)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_from_rot(r: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] -> roll, pitch, yaw [3] (inverse of ``rot_from_rpy``)."""
    pitch = -np.arcsin(np.clip(r[2, 0], -1.0, 1.0))
    return np.array([np.arctan2(r[2, 1], r[2, 2]), pitch, np.arctan2(r[1, 0], r[0, 0])])


def rot_from_quat(q: np.ndarray) -> np.ndarray:
    """Quaternion wxyz [4] (normalised here) -> rotation [3, 3]."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_rot(r: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] -> quaternion wxyz [4] with w >= 0."""
    w = np.sqrt(max(0.0, 1.0 + np.trace(r))) / 2.0
    x = np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2.0
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def tool_axis_angle(rot: np.ndarray, home_rot: np.ndarray) -> float:
    """Angle (rad) between the tool axes (local z) of two orientations [3, 3]."""
    c = float(np.dot(np.asarray(rot)[:, 2], np.asarray(home_rot)[:, 2]))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


# -- sampling --------------------------------------------------------------------------------
def tilt_offset(
    rng: np.random.Generator, max_tilt: float = ORIENT_TILT, max_yaw: float = ORIENT_YAW
) -> np.ndarray:
    """A tool-frame offset [3, 3]: tilt by an angle in [0, max_tilt] (uniform over the
    disc of tilt vectors) about a horizontal tool-frame axis, then a turn in
    [-max_yaw, max_yaw] about the tool axis."""
    direction = rng.uniform(0.0, 2.0 * np.pi)
    angle = max_tilt * np.sqrt(rng.uniform())
    tilt = rot_from_rotvec(angle * np.array([np.cos(direction), np.sin(direction), 0.0]))
    return tilt @ rot_from_rotvec([0.0, 0.0, rng.uniform(-max_yaw, max_yaw)])


def target_rotation(home_rot: np.ndarray, strategy: str, rng: np.random.Generator) -> np.ndarray:
    """The orientation [3, 3] of a probe target: home [3, 3] composed with a small
    tool-frame offset (``random``, ``r``); home itself (``xy``, ``z``)."""
    home_rot = np.asarray(home_rot, np.float64)
    if strategy_tilt(strategy) > 0.0:
        return home_rot @ tilt_offset(rng)
    return home_rot.copy()


def target_position(
    lo: np.ndarray,
    hi: np.ndarray,
    current_pos: np.ndarray,
    strategy: str,
    rng: np.random.Generator,
) -> np.ndarray:
    """A probe target's position [3]: the strategy's axes uniform in the box ``lo``/``hi``
    [3], the others the current value; z raised to the box's floor (probing stays above
    the task objects)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (lo <= hi).all():
        raise ValueError(f"workspace box needs lo <= hi, both [3]; got {lo}, {hi}")
    pos = np.asarray(current_pos, np.float64).copy()
    sampled = rng.uniform(lo, hi)
    mask = np.array(moves_position(strategy))
    pos[mask] = sampled[mask]
    pos[2] = max(pos[2], lo[2])
    return pos
