"""Per-pixel Plücker ray maps of an orbit camera (numpy only: usable on the robot side).

For pixel (u, v) of an H x W image (u the column, v the row from the top, both from 0) the
world-frame ray through the pixel's centre has direction ``d = R^T K^-1 [u+.5, v+.5, 1]``
(normalised) and moment ``m = c x d`` (c the camera centre); the map stacks ``(d, m)`` as
[6, H, W]. A point p lies on the ray iff ``p x d = m``.

Conventions are MuJoCo's free camera as the env renders it (``icwm.envs.camera``): fovy is
the *vertical* field of view and both axes share one focal length, ``f = (H/2) /
tan(fovy/2)``; the principal point is the image centre ``(W/2, H/2)``; row 0 is the top
of the image (``mujoco.Renderer.render`` returns it top first). R's rows are the camera's
right, down and forward axes in the world frame (OpenCV's camera frame), so ``x_cam = R (p
- c)`` and the pixel of p is ``K x_cam / z``. tests/envs/test_raymap.py checks this against
MuJoCo's own render camera (``mjv_updateScene``) and against rendered pixels.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from icwm.envs.psi import CameraConfig

RAY_CHANNELS = 6  # (d_x, d_y, d_z, m_x, m_y, m_z)


def camera_axes_world(cam: CameraConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre [3], R [3, 3] world -> camera (rows: right, down, forward)) of an orbit
    camera; forward points from the camera to its look-at point, world +z is up."""
    az, el = math.radians(cam.azimuth_deg), math.radians(cam.elevation_deg)
    centre = np.asarray(cam.position(), dtype=np.float64)
    forward = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    right = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.cross(right, forward)
    return centre, np.stack([right, -up, forward])


def intrinsics(cam: CameraConfig, height: int, width: int) -> np.ndarray:
    """K [3, 3] for an H x W image: one focal length from the vertical fov, centred."""
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height} x {width}")
    f = (height / 2.0) / math.tan(math.radians(cam.fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def project_pixels(cam: CameraConfig, points: np.ndarray, height: int, width: int) -> np.ndarray:
    """World points [..., 3] -> continuous pixel coordinates [..., 2] (column, row): pixel
    (u, v) covers [u, u+1) x [v, v+1), so its centre is at (u + 0.5, v + 0.5)."""
    centre, rot = camera_axes_world(cam)
    x = (np.asarray(points, dtype=np.float64) - centre) @ rot.T @ intrinsics(cam, height, width).T
    return x[..., :2] / x[..., 2:3]


@functools.lru_cache(maxsize=512)
def _ray_map(cam: CameraConfig, height: int, width: int) -> np.ndarray:
    centre, rot = camera_axes_world(cam)
    k_inv = np.linalg.inv(intrinsics(cam, height, width))
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    pixels = np.stack([u, v, np.ones_like(u)], axis=-1)  # [H, W, 3]
    d = pixels @ k_inv.T @ rot  # R^T K^-1 [u, v, 1], row-vector form
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    m = np.cross(centre, d)
    out = np.ascontiguousarray(np.concatenate([d, m], axis=-1).transpose(2, 0, 1), np.float32)
    out.setflags(write=False)
    return out


def ray_map(cam: CameraConfig, height: int, width: int | None = None) -> np.ndarray:
    """The camera's Plücker ray map [6, H, W] float32 (d then m; read-only, cached)."""
    width = height if width is None else width
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height} x {width}")
    return _ray_map(cam, int(height), int(width))


def ray_point_distance(rays: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance of points [..., 3] from Plücker rays [..., 6]: |p x d - m| for unit d."""
    d, m = rays[..., :3], rays[..., 3:]
    return np.linalg.norm(np.cross(points, d) - m, axis=-1)
