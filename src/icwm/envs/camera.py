"""Orbit cameras: MuJoCo free cameras set from a ``CameraConfig`` (no scene rebuild) and
the matching pinhole projection used for keypoints.

psi.py puts the camera at ``lookat + d (cos el cos az, cos el sin az, sin el)``; a MuJoCo
free camera sits at ``lookat - d * forward(az_mj, el_mj)``, so ``az_mj = az + 180`` and
``el_mj = -el``. Both have world +z up in the image, so the two agree exactly (tested).

Keypoint coordinates are ``(u, v)`` in [-1, 1]: u grows left to right and v top to bottom
over the image, (0, 0) is the image centre; points outside the view fall outside [-1, 1].
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np

from icwm.envs.psi import CameraConfig


def free_camera(cam: CameraConfig, out: mujoco.MjvCamera | None = None) -> mujoco.MjvCamera:
    """A MuJoCo free camera on psi's orbit (fovy is a model visual setting: see render)."""
    c = out if out is not None else mujoco.MjvCamera()
    c.type = mujoco.mjtCamera.mjCAMERA_FREE
    c.lookat[:] = cam.lookat
    c.distance = cam.distance
    c.azimuth = cam.azimuth_deg + 180.0
    c.elevation = -cam.elevation_deg
    return c


@functools.lru_cache(maxsize=256)
def camera_axes(cam: CameraConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre [3], right [3], up [3], forward [3]) of the camera in the world frame."""
    az, el = math.radians(cam.azimuth_deg), math.radians(cam.elevation_deg)
    centre = np.asarray(cam.position())
    # forward points from the camera to lookat; right = forward x world-z; up = right x fwd
    forward = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    right = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    for v in (centre, forward, right, up):
        v.setflags(write=False)
    return centre, right, up, forward


def project(cam: CameraConfig, points: np.ndarray) -> np.ndarray:
    """World points [..., 3] -> normalised image coordinates [..., 2] (u right, v down).

    Square images assumed (the env renders H == W), so one tan(fovy/2) serves both axes.
    """
    centre, right, up, forward = camera_axes(cam)
    rel = np.asarray(points, dtype=np.float64) - centre
    depth = rel @ forward
    depth = np.where(np.abs(depth) < 1e-6, 1e-6, depth)
    t = math.tan(math.radians(cam.fovy_deg) / 2.0)
    u = (rel @ right) / (depth * t)
    v = -(rel @ up) / (depth * t)
    return np.stack([u, v], axis=-1)


def to_pixels(uv: np.ndarray, size: int) -> np.ndarray:
    """Normalised [-1, 1] coordinates -> (column, row) pixel coordinates (float)."""
    return (np.asarray(uv) + 1.0) * (size / 2.0) - 0.5


class ViewRenderer:
    """Offscreen renderers per image size over one model; renders any orbit camera."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._cam = mujoco.MjvCamera()

    def _renderer(self, size: int) -> mujoco.Renderer:
        if size not in self._renderers:
            self._renderers[size] = mujoco.Renderer(self.model, size, size)
        return self._renderers[size]

    def render(self, data: mujoco.MjData, cam: CameraConfig, size: int) -> np.ndarray:
        """[size, size, 3] uint8 from an orbit camera."""
        r = self._renderer(size)
        # A free camera's field of view is the model's visual fovy, a runtime value.
        self.model.vis.global_.fovy = cam.fovy_deg
        r.update_scene(data, camera=free_camera(cam, self._cam))
        return r.render()

    def render_named(self, data: mujoco.MjData, camera: str, size: int) -> np.ndarray:
        """[size, size, 3] uint8 from a camera defined in the model (e.g. "wrist")."""
        r = self._renderer(size)
        r.update_scene(data, camera=camera)
        return r.render()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
