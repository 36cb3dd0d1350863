"""Rotations, numpy only: the one set shared by the simulators (``icwm.envs``) and the
robot-side client (``icwm.client``), which must not need torch or MuJoCo.

Conventions: rotations are [3, 3] matrices; quaternions are wxyz (MuJoCo's order);
roll-pitch-yaw is extrinsic x-y-z, ``R = Rz(yaw) Ry(pitch) Rx(roll)``; a rotation vector
is axis * angle with the angle in [0, pi].

The simulator's inner loop (``icwm.envs.controller``: IK and the tabletop's pose readout)
calls MuJoCo's C conversions (``mju_mat2Quat``, ``mju_quat2Vel``) instead; they agree with
these to rounding, and the recorded datasets depend on them bit for bit.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "actions_about_z",
    "quat_from_rot",
    "rot_from_quat",
    "rot_from_rotvec",
    "rot_from_rpy",
    "rotvec_from_rot",
    "rpy_from_rot",
]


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
    """Rotation [..., 3, 3] -> roll, pitch, yaw [..., 3] (inverse of ``rot_from_rpy``)."""
    r = np.asarray(r)
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    roll, yaw = np.arctan2(r[..., 2, 1], r[..., 2, 2]), np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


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
    """Rotation [3, 3] -> unit quaternion wxyz [4] with w >= 0 (Shepperd's method: from
    the largest of w, x, y, z, so it stays exact near half turns, e.g. LIBERO's
    gripper-down home)."""
    m = np.asarray(r, np.float64)
    tr = float(np.trace(m))
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def actions_about_z(actions: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Actions [..., 7] (translation [3], rotation vector [3], gripper) with both 3-vectors
    turned by ``angle`` (radians; a scalar or one per leading row [...]) about the z axis.

    A camera that orbits the scene by an azimuth sees the same motion turned by it: a chunk
    in the camera's yaw frame is ``actions_about_z(world, -azimuth)``, and turned back by
    ``+azimuth`` it is a world command again (``SmallBackboneConfig.action_frame``).
    """
    a = np.array(actions, dtype=np.float32, copy=True)
    if a.shape[-1] != 7:
        raise ValueError(f"actions must be [..., 7], got shape {a.shape}")
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    while c.ndim < a.ndim - 1:  # one angle per leading row: broadcast over the rest
        c, s = c[..., None], s[..., None]
    for i in (0, 3):
        x, y = a[..., i].astype(np.float64), a[..., i + 1].astype(np.float64)
        a[..., i], a[..., i + 1] = c * x - s * y, s * x + c * y
    return a
