"""Estimated camera rays: exp_ray's input, predicted instead of given.

exp_ray, told the camera's per-pixel Plücker rays (``icwm.envs.raymap``), acts at views it
never trained on far better than any other variant (docs/science.md): the geometry of each
image keypoint is what this backbone needs. ``SmallBackboneConfig.ray_estimate`` gives every
other variant a small network that predicts those per-keypoint rays [K, 6] and feeds the
prediction to the observation MLP exactly where exp_ray reads the true ones.

The estimate is trained against the true rays as an auxiliary target (training batches
carry ``ray_map``; the policy never receives one), so psi is supervision at training time
only, for every variant alike. What the estimator may read is the variant's own input:

- mv and exp: the query image's features (one frame; on the box layout it shows the view);
- icwm: the same, plus a summary of its clips. Each clip contributes its keypoints' image
  motion m [2K], its summed command u [6] and their products u_t m^T [3 x 2K] (how this
  camera maps a commanded translation to image motion: the lesson of ``clip_bilinear``),
  through one MLP, mean-pooled over the valid clips. No clips (mv, exp, the no-context
  ablation) pool to zeros, so every variant builds the same parameters.

Two forms of the estimate (``SmallBackboneConfig.ray_estimate_form``). "rays": the head
predicts the K rays [K, 6] freely; at views no training camera had it is biased (docs/
science.md: its error at 135 / 225 degrees is that of a camera ~15 degrees off). "camera":
the head predicts the orbit camera itself (azimuth as a unit vector, elevation, distance,
field of view; 5 numbers) and the rays follow in closed form at the query's keypoints
(``orbit_rays``, the geometry of ``icwm.envs.raymap``), so every estimate is a real
camera's rays and a new view is a new value of a smooth parameter, not a new output
pattern. Both are trained by the same ray loss against the true map.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from icwm.models.calibration import MOTION_DIM, TRANSLATION_DIM
from icwm.models.encoders import RAY_CHANNELS

CAMERA_PARAMS = 5  # (cos az, sin az) unnormalised, elevation, distance, fov
# The "camera" head's outputs are offsets from the nominal camera in these units, so a
# zero output is the nominal camera and the training spread is about one unit.
# The nominal camera is icwm.envs.psi.CameraConfig's default, restated here because a model
# does not import the simulator (tests/models/test_ray_estimate.py checks they agree).
NOMINAL_ELEVATION_DEG, NOMINAL_DISTANCE, NOMINAL_FOVY_DEG = 35.0, 1.3, 45.0
NOMINAL_LOOKAT = (0.0, 0.0, 0.0)
_EL0, _EL_SCALE = math.radians(NOMINAL_ELEVATION_DEG), math.radians(10.0)
_DIST0, _DIST_SCALE = NOMINAL_DISTANCE, 0.15
_FOV0, _FOV_SCALE = math.radians(NOMINAL_FOVY_DEG), math.radians(5.0)


def decode_camera(raw: torch.Tensor) -> dict[str, torch.Tensor]:
    """The "camera" head's outputs [B, 5] -> azimuth, elevation, fovy (radians) and
    distance (metres), each [B]."""
    az = torch.atan2(raw[:, 1], raw[:, 0])
    return {
        "azimuth": az,
        "elevation": _EL0 + _EL_SCALE * raw[:, 2],
        "distance": _DIST0 + _DIST_SCALE * raw[:, 3],
        "fovy": _FOV0 + _FOV_SCALE * raw[:, 4],
    }


def orbit_rays(
    camera: dict[str, torch.Tensor], points: torch.Tensor, size: int, align_corners: bool
) -> torch.Tensor:
    """Plücker rays [B, K, 6] through image points [B, K, 2] ((x, y) in [-1, 1], as
    ``read_rays`` reads them) of orbit cameras (``decode_camera``'s [B] tensors) looking at
    the origin, in a size x size image; differentiable in the camera. The same geometry
    as ``icwm.envs.raymap.ray_map`` (tests/models/test_ray_estimate.py checks it there)."""
    az, el = camera["azimuth"][:, None], camera["elevation"][:, None]  # [B, 1]
    dist, fovy = camera["distance"][:, None], camera["fovy"][:, None]
    ca, sa, ce, se = torch.cos(az), torch.sin(az), torch.cos(el), torch.sin(el)
    back = torch.stack([ce * ca, ce * sa, se], dim=-1)  # [B, 1, 3]: from look-at to camera
    centre = torch.tensor(NOMINAL_LOOKAT, dtype=points.dtype) + dist[..., None] * back
    forward, right = -back, torch.stack([-sa, ca, torch.zeros_like(sa)], dim=-1)
    up = torch.cross(right, forward, dim=-1)
    # pixel coordinates of the points, then the camera-frame direction K^-1 [u, v, 1]
    scale = (size - 1) / 2.0 if align_corners else size / 2.0
    offset = 0.5 if align_corners else 0.0
    pixel = (points + 1.0) * scale + offset - size / 2.0  # [B, K, 2], from the centre
    focal = (size / 2.0) / torch.tan(fovy / 2.0)  # [B, 1]
    x, y = pixel[..., 0] / focal, pixel[..., 1] / focal  # [B, K]
    d = x[..., None] * right + y[..., None] * (-up) + forward  # R^T K^-1 [u, v, 1]
    d = d / d.norm(dim=-1, keepdim=True)
    m = torch.cross(centre.expand_as(d), d, dim=-1)
    return torch.cat([d, m], dim=-1)


class RayEstimator(nn.Module):
    """(query features [B, F], clips' motion [B, N, F] / moves [B, N, 6] / valid [B, N])
    -> per-keypoint rays [B, K, 6] of the query camera."""

    def __init__(
        self,
        feature_dim: int,
        n_points: int,
        hidden: int,
        form: str = "rays",
        image_size: int = 64,
        align_corners: bool = True,
    ):
        super().__init__()
        self.n_points, self.hidden, self.form = n_points, hidden, form
        self.image_size, self.align_corners = image_size, align_corners
        point_dims = 2 * n_points
        self.clip_mlp = nn.Sequential(
            nn.Linear(point_dims + MOTION_DIM + TRANSLATION_DIM * point_dims, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
        )
        self.head = nn.Sequential(
            nn.Linear(feature_dim + hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, CAMERA_PARAMS if form == "camera" else RAY_CHANNELS * n_points),
        )

    def pool_clips(
        self, motion: torch.Tensor, moves: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """[B, N, F], [B, N, 6], [B, N] -> the clips' summary [B, hidden] (0 without clips)."""
        m = motion[..., : 2 * self.n_points]
        u = moves[..., :TRANSLATION_DIM]
        product = (u[..., :, None] * m[..., None, :]).flatten(2)  # [B, N, 3 * 2K]
        per_clip = self.clip_mlp(torch.cat([m, moves, product], dim=-1))  # [B, N, hidden]
        w = valid.to(per_clip.dtype)[..., None]
        return (per_clip * w).sum(1) / w.sum(1).clamp(min=1.0)

    def forward(
        self,
        query: torch.Tensor,
        motion: torch.Tensor | None = None,
        moves: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        clips_camera: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """query features [B, F] (the first 2K: the keypoints' (x, y)); the clips' tensors,
        or None for a model without clips. ``clips_camera`` [B, 4] (NaN entries keep the
        estimate's): a "camera" estimate's azimuth and elevation (radians) replaced, and
        its distance by ``reach / tan(fovy / 2) + offset`` (columns 2 and 3, with the
        estimate's own fovy): what the clips' geometry read (clips_geometry)."""
        if self.form != "camera":
            if clips_camera is not None:
                raise ValueError(
                    "a camera from the clips (ray_source='clips_geometry') needs a model "
                    "trained with ray_estimate_form='camera'"
                )
            out = self.raw(query, motion, moves, valid)
            return out.view(len(query), self.n_points, RAY_CHANNELS)
        camera = self.camera(query, motion, moves, valid, clips_camera=clips_camera)
        return orbit_rays(camera, self.points(query), self.image_size, self.align_corners)

    def camera(
        self, query: torch.Tensor, *clips: torch.Tensor, clips_camera: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """A "camera" estimate as ``decode_camera``'s [B] tensors from the query and the
        clips' (motion, moves, valid) as ``forward`` takes them (none: no clips), with
        ``clips_camera``'s entries in place of the estimate's where they are not NaN."""
        if self.form != "camera":
            raise ValueError(f"a {self.form!r} estimate has no camera: use form='camera'")
        camera = decode_camera(self.raw(query, *clips))
        if clips_camera is not None:
            given = clips_camera.to(camera["azimuth"].dtype)
            distance = given[:, 2] / torch.tan(camera["fovy"] / 2) + given[:, 3]
            for name, value in (
                ("azimuth", given[:, 0]), ("elevation", given[:, 1]), ("distance", distance)
            ):  # fmt: skip
                camera[name] = torch.where(value.isnan(), camera[name], value)
        return camera

    def points(self, query: torch.Tensor) -> torch.Tensor:
        """The query's keypoints [B, K, 2] from its features [B, F]."""
        return query[:, : 2 * self.n_points].float().reshape(len(query), self.n_points, 2)

    def raw(self, query, motion=None, moves=None, valid=None) -> torch.Tensor:
        """The head's output: [B, 6K] rays, or [B, 5] camera (``decode_camera``)."""
        if motion is None:
            summary = query.new_zeros(len(query), self.hidden)
        else:
            summary = self.pool_clips(motion.to(query.dtype), moves.to(query.dtype), valid)
        return self.head(torch.cat([query, summary], dim=-1))


def rays_about_z(rays: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Plücker rays [B, K, 6] (direction, moment) turned by ``angle`` [B] (radians) about
    the z axis: both 3-vectors turn (the moment of a turned line is the turned moment).
    ``rays_about_z(orbit_rays(camera), -azimuth)`` is that camera's rays at azimuth 0."""
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]  # [B, 1]
    out = rays.clone()
    for i in (0, 3):
        x, y = rays[..., i], rays[..., i + 1]
        out[..., i], out[..., i + 1] = c * x - s * y, s * x + c * y
    return out


def noisy_camera(
    camera_params: torch.Tensor | None, noise: tuple[float, ...], device: torch.device
) -> dict[str, torch.Tensor]:
    """The true cameras ``camera_params`` [B, 4] (azimuth, elevation, distance, fovy;
    radians and metres) moved by Gaussian noise of std ``noise`` (degrees, degrees,
    metres, degrees), as ``decode_camera``'s [B] tensors: what an estimate's error looks
    like (``ray_policy_input="noisy_camera"``)."""
    if camera_params is None:
        raise ValueError(
            "ray_policy_input='noisy_camera' needs batch['camera_params'] [B, 4] "
            "(icwm.train.batches.RayMapCollate adds it)"
        )
    az, el, dist, fov = noise
    p = torch.as_tensor(camera_params, device=device).float()
    std = p.new_tensor([math.radians(az), math.radians(el), dist, math.radians(fov)])
    p = p + std * torch.randn_like(p)
    return {"azimuth": p[:, 0], "elevation": p[:, 1], "distance": p[:, 2], "fovy": p[:, 3]}
