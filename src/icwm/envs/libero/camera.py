"""The LIBERO agentview camera on an orbit, and the image conventions of the harnesses.

Pure numpy (no LIBERO import), so it is tested on any machine.

**Orbit (the LIBERO-Plus convention).** LIBERO places a fixed ``agentview`` camera per
scene. A psi camera is applied to it as a rigid motion of position *and* orientation:

1. elevation: rotate about the horizontal axis through the pivot that is perpendicular
   to the camera's direction, by ``psi.elevation_deg - 35`` degrees (35 is
   ``CameraConfig``'s default, so the default psi keeps LIBERO's own elevation);
2. distance: scale the offset from the pivot by ``psi.distance / 1.3`` (1.3: the default);
3. azimuth: rotate about the world z-axis through the pivot by ``psi.azimuth_deg``.

So ``azimuth_deg = 0`` (with the other fields at their defaults) is exactly LIBERO's
agentview, and the paper's 14 azimuths are rotations away from it (180: behind the
robot). The pivot is the scene's workspace centre (the table surface, LIBERO's
``workspace_offset``) plus ``psi.lookat``; LIBERO-Plus pivots its elevation about
(0, 0, 0.8), 10 cm under the 0.9 m kitchen table surface: pass ``lookat=(0, 0, -0.1)``
to match it there. ``fovy`` is ``psi.fovy_deg`` (LIBERO's agentview is 45 too).

**Images.** robosuite renders OpenGL-style, bottom row first (the view upside down).
The common harnesses (OpenVLA, openpi) render at 256 px, rotate 180 degrees
(``img[::-1, ::-1]``: upright but mirrored left-right) and resize to 224;
``IMAGE_CONVENTIONS`` names the choices (``rot180`` is the default).
"""

from __future__ import annotations

import math

import numpy as np

from icwm.envs.psi import CameraConfig
from icwm.geometry import quat_from_rot, rot_from_quat, rot_from_rotvec

DEFAULT_ELEVATION_DEG = CameraConfig.elevation_deg  # psi values that mean "LIBERO's own"
DEFAULT_DISTANCE = CameraConfig.distance
# name -> what is applied to robosuite's raw (bottom-up) render
IMAGE_CONVENTIONS = {
    "rot180": "img[::-1, ::-1]: the harnesses' convention (OpenVLA, openpi); default",
    "upright": "img[::-1]: the camera's true view, top row first",
    "raw": "robosuite's OpenGL buffer as is (bottom row first)",
}


def orbit_pose(
    base_pos: np.ndarray, base_quat: np.ndarray, pivot: np.ndarray, cam: CameraConfig
) -> tuple[np.ndarray, np.ndarray]:
    """LIBERO's default camera (pos [3], quat wxyz [4]) moved by psi's ``cam`` about
    ``pivot`` [3] (the scene centre; ``cam.lookat`` is added to it). -> (pos, quat)."""
    pivot = np.asarray(pivot, dtype=np.float64) + np.asarray(cam.lookat, dtype=np.float64)
    offset = np.asarray(base_pos, dtype=np.float64) - pivot
    horizontal = np.array([offset[0], offset[1], 0.0])
    if np.linalg.norm(horizontal) < 1e-9:  # camera straight above: any horizontal axis
        horizontal = np.array([1.0, 0.0, 0.0])
    # Raising the camera = rotating its offset toward +z about z x horizontal's normal.
    tilt_axis = np.cross(horizontal, [0.0, 0.0, 1.0])
    d_el = math.radians(cam.elevation_deg - DEFAULT_ELEVATION_DEG)
    tilt = rot_from_rotvec(d_el * tilt_axis / np.linalg.norm(tilt_axis))
    rot = rot_from_rotvec([0.0, 0.0, math.radians(cam.azimuth_deg)]) @ tilt
    pos = pivot + rot @ (offset * (cam.distance / DEFAULT_DISTANCE))
    return pos, quat_from_rot(rot @ rot_from_quat(base_quat))


def spherical(pos: np.ndarray, pivot: np.ndarray) -> tuple[float, float, float]:
    """(azimuth deg from world +x, elevation deg, distance) of ``pos`` about ``pivot``."""
    v = np.asarray(pos, dtype=np.float64) - np.asarray(pivot, dtype=np.float64)
    az = math.degrees(math.atan2(v[1], v[0])) % 360.0
    el = math.degrees(math.atan2(v[2], math.hypot(v[0], v[1])))
    return az, el, float(np.linalg.norm(v))


def project(
    pos: np.ndarray, quat: np.ndarray, fovy_deg: float, points: np.ndarray, convention: str
) -> np.ndarray:
    """World points [..., 3] -> normalised image coordinates [..., 2] (u right, v down,
    in [-1, 1] inside the image) *of the image as returned under ``convention``*.

    A MuJoCo camera looks along its frame's -z with +y up (square images)."""
    rmat = rot_from_quat(quat)
    rel = (np.asarray(points, dtype=np.float64) - np.asarray(pos)) @ rmat  # camera frame
    depth = np.maximum(-rel[..., 2], 1e-6)
    t = math.tan(math.radians(fovy_deg) / 2.0)
    u, v = rel[..., 0] / (depth * t), -rel[..., 1] / (depth * t)  # the true (upright) view
    if convention == "rot180":  # raw is the view upside down; rotated, it is mirrored
        u = -u
    elif convention == "raw":
        v = -v
    elif convention != "upright":
        raise ValueError(
            f"unknown image convention {convention!r}; valid: {list(IMAGE_CONVENTIONS)}"
        )
    return np.stack([u, v], axis=-1)


def apply_convention(raw: np.ndarray, convention: str) -> np.ndarray:
    """robosuite's raw render [H, W, 3] -> the image under ``convention`` (a copy)."""
    if convention == "rot180":
        return np.ascontiguousarray(raw[::-1, ::-1])
    if convention == "upright":
        return np.ascontiguousarray(raw[::-1])
    if convention == "raw":
        return np.array(raw)
    raise ValueError(f"unknown image convention {convention!r}; valid: {list(IMAGE_CONVENTIONS)}")


def resize(img: np.ndarray, size: int) -> np.ndarray:
    """[H, W, 3] uint8 -> [size, size, 3] (PIL bilinear, antialiased when shrinking)."""
    if img.shape[0] == size and img.shape[1] == size:
        return img
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((size, size), Image.BILINEAR))
