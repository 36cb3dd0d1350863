"""The camera from the clips' geometry: a world model in closed form.

The learned camera estimate (``icwm.models.ray_estimate``) halves MV's error at views no
training camera had, but it leans back into the trained range: at 135 and 225 degrees it
reads about 123 and 237 (docs/science.md). A regressor does not name values its targets
never had. Geometry does. A clip commands a translation u [3] (the summed command, in the
world frame, whatever the camera) and the tool centre point (TCP) moves in the image by
m [2]. For an orbit camera at azimuth a and elevation e looking at the origin, a small
world motion dp moves an image point at normalised coordinates (x, y) by

    m ~ s * [right - x' forward ; -up - y' forward] . dp,   x' = x tan(fovy / 2), ...

with right, up, forward the camera's axes (``orbit_rays``' convention) and s > 0 one
scale (focal length over depth times the controller's gain). So a few clips pin (a, e)
down: ``orbit_view_from_clips`` searches a grid of (a, e) for the direction pattern that
explains the clips' motions best, with s solved in closed form per candidate. With the
simulator's true TCP points this reads 135 and 225 degrees to 2.5 and 2.4 degrees from 5
clips, unbiased (2026-12-24, ``benchmarks/clips_geometry_error.py``, docs/science.md).
The scale s gives the distance once the controller's gain is known: the
``DistanceCalibration`` fit on the training cameras' pools reads 1.0 and 1.6 m, outside
the trained 1.18-1.42, without bias.

What it needs from the image is where the TCP is, to a fraction of a pixel: the clips move
it ~3.3 px (64 px images), so the policy's frozen 16-keypoint encoder is too coarse (a head
on its keypoints, trained on demo and probe frames, is 1.3 px off and its motion 1.7 px;
2026-12-24). ``TcpDetector`` is a separate small network trained to regress the
rendered TCP point (``icwm train tcp-detector``); it reads only images, never the camera.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn

from icwm.models.config import ModelConfig
from icwm.models.encoders import RGBEncoder
from icwm.models.small_config import SmallBackboneConfig

WEIGHTS, META = "tcp_detector.safetensors", "tcp_detector.json"
AZIMUTH_STEP_DEG = 1.0
ELEVATION_GRID_DEG = (10.0, 66.0, 2.0)  # start, stop (exclusive), step: past every trained one


class OrbitView(NamedTuple):
    """``orbit_view_from_clips``' answer, each [B]: azimuth and elevation (radians) and the
    motion scale s (image motion, in [-1, 1] units, per commanded metre along the
    direction pattern: the controller's gain over the depth times tan(fovy / 2))."""

    azimuth: torch.Tensor
    elevation: torch.Tensor
    scale: torch.Tensor


@dataclasses.dataclass(frozen=True)
class DistanceCalibration:
    """The camera distance from the clips' motion scale: distance = reach / tan(fovy / 2)
    + offset, with reach = gain / s and offset = height * sin(elevation).

    s is the controller's gain over the TCP's depth (in tan(fovy / 2) units), so the depth
    is gain / (s tan(fovy / 2)); the TCP sits about ``height`` above the look-at point, so
    the camera distance is the depth plus height * sin(elevation). ``gain`` and ``height``
    are fit once, by least squares, on probe pools of the training cameras
    (``fit_distance_calibration``: the camera a training-time target, as for the
    detector). The fovy is the learned estimate's: the motion scale alone cannot tell a
    zoom from a dolly."""

    gain: float
    height: float

    def terms(self, view: OrbitView) -> tuple[torch.Tensor, torch.Tensor]:
        """(reach, offset) [B] each for ``view``: distance = reach / tan(fovy / 2) + offset."""
        reach = self.gain / view.scale.clamp(min=1e-6)
        return torch.where(view.scale > 0, reach, math.nan), self.height * view.elevation.sin()


def fit_distance_calibration(
    views: OrbitView, fovy: torch.Tensor, distance: torch.Tensor
) -> DistanceCalibration:
    """Least squares of distance = gain / (s tan(fovy / 2)) + height sin(elevation) over
    read clips ``views`` [P] of cameras with known ``fovy`` and ``distance`` [P]."""
    depth = 1.0 / (views.scale.double() * torch.tan(fovy.double() / 2))
    design = torch.stack([depth, views.elevation.double().sin()], -1)  # [P, 2]
    ok = torch.isfinite(design).all(-1) & (views.scale > 0)
    if int(ok.sum()) < 2:
        raise ValueError("fit_distance_calibration needs at least 2 read views with motion")
    coef = torch.linalg.lstsq(design[ok], distance.double()[ok, None]).solution[:, 0]
    return DistanceCalibration(gain=float(coef[0]), height=float(coef[1]))


class TcpDetector(nn.Module):
    """RGB images uint8 [B, 3, H, W] -> the TCP's image point [B, 2] in [-1, 1] ((x, y),
    the layout of the simulator's keypoints): a conv stem with spatial softmax keypoints
    (``RGBEncoder``) and an MLP head."""

    def __init__(
        self,
        image_size: int = 64,
        conv_channels: tuple[int, ...] = (32, 32, 32),
        spatial_keypoints: int = 16,
        hidden: int = 128,
    ):
        super().__init__()
        self.arch = {
            "image_size": image_size,
            "conv_channels": list(conv_channels),
            "spatial_keypoints": spatial_keypoints,
            "hidden": hidden,
        }
        small = SmallBackboneConfig(
            conv_channels=tuple(conv_channels), spatial_keypoints=spatial_keypoints
        )
        self.encoder = RGBEncoder(ModelConfig(obs_mode="rgb", image_size=image_size, small=small))
        self.head = nn.Sequential(
            nn.Linear(self.encoder.out_dim, hidden), nn.GELU(), nn.Linear(hidden, 2)
        )
        # set by ``icwm train tcp-detector`` (None in detectors saved before 2026-12-24)
        self.distance_calibration: DistanceCalibration | None = None

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(images))

    @torch.no_grad()
    def points(self, images: torch.Tensor, batch: int = 512) -> torch.Tensor:
        """[M, 3, H, W] -> [M, 2], in chunks, without gradients."""
        out = [self(images[i : i + batch]) for i in range(0, len(images), batch)]
        return torch.cat(out) if out else images.new_zeros(0, 2, dtype=torch.float32)

    def save(self, out: str | Path, meta: dict) -> Path:
        """Writes ``tcp_detector.safetensors`` and ``tcp_detector.json`` (architecture +
        ``meta``) into ``out``, each atomically."""
        from safetensors.torch import save_file

        from icwm.io import write_json_atomic

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tmp = out / (WEIGHTS + ".tmp")
        save_file({k: v.contiguous() for k, v in self.state_dict().items()}, str(tmp))
        tmp.replace(out / WEIGHTS)
        if self.distance_calibration is not None:
            meta = {**meta, "distance_calibration": dataclasses.asdict(self.distance_calibration)}
        write_json_atomic(out / META, {"arch": self.arch, **meta})
        return out

    @classmethod
    def load(cls, path: str | Path) -> TcpDetector:
        from safetensors.torch import load_file

        path = Path(path)
        if not (path / WEIGHTS).is_file() or not (path / META).is_file():
            raise FileNotFoundError(
                f"{path} is not a TCP detector (needs {WEIGHTS} and {META}); train one with "
                "`icwm train tcp-detector`"
            )
        meta = json.loads((path / META).read_text())
        arch = meta["arch"]
        detector = cls(
            image_size=arch["image_size"],
            conv_channels=tuple(arch["conv_channels"]),
            spatial_keypoints=arch["spatial_keypoints"],
            hidden=arch["hidden"],
        )
        detector.load_state_dict(load_file(str(path / WEIGHTS)))
        if "distance_calibration" in meta:
            detector.distance_calibration = DistanceCalibration(**meta["distance_calibration"])
        return detector.eval()


def _grid(dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    az = torch.deg2rad(torch.arange(0.0, 360.0, AZIMUTH_STEP_DEG, dtype=dtype))
    el = torch.deg2rad(torch.arange(*ELEVATION_GRID_DEG, dtype=dtype))
    return torch.meshgrid(az, el, indexing="ij")  # [A, E] each


def orbit_view_from_clips(
    start: torch.Tensor,
    motion: torch.Tensor,
    moves: torch.Tensor,
    valid: torch.Tensor,
    fovy: torch.Tensor,
    outlier_factor: float = 0.0,
) -> OrbitView:
    """The orbit camera's azimuth and elevation [B] each, radians, that best explain each
    batch row's clips, and the motion scale there.

    start [B, N, 2]: the TCP point at each clip's start ((x, y) in [-1, 1]); motion
    [B, N, 2]: its image motion over the clip; moves [B, N, 3]: the clip's summed commanded
    translation; valid [B, N]; fovy [B] (radians; the model's own estimate, or nominal).
    Rows without a valid clip get NaN: the caller keeps its other estimate there.

    outlier_factor > 0: read twice; the second time without the clips whose motion misses
    the first answer's by more than ``outlier_factor`` times the row's median miss (image
    distance). A detector far from its training frames (the camera at 1.0 m) puts about
    one clip in ten several pixels off, and least squares follows those; with Gaussian
    misses a factor of 3 drops about 0.2 % of the clips (docs/science.md)."""
    view = _fit_orbit_view(start, motion, moves, valid, fovy)
    if outlier_factor <= 0:
        return view
    miss = clip_misses(view, start, motion, moves, fovy)  # [B, N]
    median = torch.where(valid, miss, math.nan).nanmedian(1).values  # [B]
    inliers = valid & (miss <= outlier_factor * median[:, None])
    return _fit_orbit_view(start, motion, moves, inliers, fovy)


def clip_misses(
    view: OrbitView,
    start: torch.Tensor,
    motion: torch.Tensor,
    moves: torch.Tensor,
    fovy: torch.Tensor,
) -> torch.Tensor:
    """[B, N]: how far each clip's image motion is from what ``view`` predicts for its
    command (in [-1, 1] units; NaN in rows ``view`` has none). Shapes as in
    ``orbit_view_from_clips``."""  # fmt: skip
    right, forward, up = (a[:, None] for a in orbit_axes(view.azimuth, view.elevation))
    tan = torch.tan(fovy / 2)[:, None]  # [B, 1]
    ahead = (forward * moves).sum(-1)  # [B, N]
    px = (right * moves).sum(-1) - start[..., 0] * tan * ahead
    py = -(up * moves).sum(-1) - start[..., 1] * tan * ahead
    s = view.scale[:, None]
    return torch.hypot(motion[..., 0] - s * px, motion[..., 1] - s * py)


def orbit_axes(
    azimuth: torch.Tensor, elevation: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The orbit camera's right, forward and up axes [..., 3] for azimuth and elevation
    [...] (radians; ``icwm.envs.camera.camera_axes``' convention)."""
    ca, sa, ce, se = azimuth.cos(), azimuth.sin(), elevation.cos(), elevation.sin()
    right = torch.stack([-sa, ca, torch.zeros_like(sa)], -1)
    forward = -torch.stack([ce * ca, ce * sa, se], -1)
    up = torch.stack([-ca * se, -sa * se, ce], -1)
    return right, forward, up


def _fit_orbit_view(
    start: torch.Tensor,
    motion: torch.Tensor,
    moves: torch.Tensor,
    valid: torch.Tensor,
    fovy: torch.Tensor,
) -> OrbitView:
    """``orbit_view_from_clips``' grid search, once."""  # fmt: skip
    dtype = start.dtype
    az, el = _grid(dtype)
    right, forward, up = orbit_axes(az, el)  # [A, E, 3] each
    tan = torch.tan(fovy / 2)[:, None, None]  # [B, 1, 1]
    x, y = start[..., 0:1] * tan, start[..., 1:2] * tan  # [B, N, 1]
    # predicted motion directions for every candidate: [B, A, E, N, 2]
    px = torch.einsum("aed,bnd->baen", right, moves) - x[:, None, None, :, 0] * torch.einsum(
        "aed,bnd->baen", forward, moves
    )
    py = -torch.einsum("aed,bnd->baen", up, moves) - y[:, None, None, :, 0] * torch.einsum(
        "aed,bnd->baen", forward, moves
    )
    w = valid.to(dtype)[:, None, None, :]  # [B, 1, 1, N]
    mx, my = motion[..., 0][:, None, None], motion[..., 1][:, None, None]  # [B, 1, 1, N]
    cross = ((px * mx + py * my) * w).sum(-1)  # [B, A, E]
    power = ((px**2 + py**2) * w).sum(-1).clamp(min=1e-12)
    scale = (cross / power).clamp(min=0.0)  # the camera looks at the motion, not through it
    observed = ((mx**2 + my**2) * w).sum(-1)
    residual = observed - 2 * scale * cross + scale**2 * power  # [B, A, E]
    best = residual.flatten(1).argmin(1)  # [B]
    azimuth, elevation = az.flatten()[best], el.flatten()[best]
    scale = scale.flatten(1).gather(1, best[:, None])[:, 0]
    none = ~valid.any(1)
    nan = torch.full_like(azimuth, math.nan)
    return OrbitView(*(torch.where(none, nan, t) for t in (azimuth, elevation, scale)))
