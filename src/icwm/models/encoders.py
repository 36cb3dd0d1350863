"""Observation and clip encoders of the small backbone.

Every image (query, clip start, clip end) goes through the same ``ObsEncoder``; a sample
holds 2N+1 images, so the encoder is the main cost and emits few tokens. Encodings depend
only on the image, which is what makes the per-clip context cache possible.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from icwm.models.config import ModelConfig
from icwm.types import ACTION_DIM

MOTION_DIM = 6  # an action's position and rotation deltas (the 7th is the gripper)


class SpatialSoftmax(nn.Module):
    """Feature maps [M, C, H, W] -> expected (x, y) of each channel [M, C, 2] in [-1, 1].

    The visuomotor standard: each channel becomes a soft keypoint, so position is explicit
    (a flatten+linear head had ~5x the action error in a trial here).
    """

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        m, c, h, w = features.shape
        attention = features.flatten(2).softmax(dim=-1).view(m, c, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=features.device, dtype=features.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=features.device, dtype=features.dtype)
        x = (attention.sum(dim=2) * xs).sum(dim=-1)
        y = (attention.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([x, y], dim=-1)


class RGBEncoder(nn.Module):
    """uint8 images [M, 3, H, W] -> features [M, 2 * spatial_keypoints]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = 3
        for i, out_channels in enumerate(cfg.small.conv_channels):
            # The first layer halves the resolution; later ones keep it for localisation.
            stride = 2 if i == 0 else 1
            layers += [nn.Conv2d(in_channels, out_channels, 3, stride, 1), nn.GELU()]
            in_channels = out_channels
        layers.append(nn.Conv2d(in_channels, cfg.small.spatial_keypoints, 1))
        self.stem = nn.Sequential(*layers)
        # PyTorch's default conv init shrinks the signal at every layer (std 0.003 after
        # this stem on real frames), which leaves every spatial softmax uniform: all
        # keypoints sat at the image centre for every image and stayed there through
        # training, so the policy was blind. He init keeps the signal's scale, and a
        # learned per-keypoint temperature (starting sharp) lets attention peak.
        for module in self.stem:
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
                nn.init.zeros_(module.bias)
        self.log_temperature = nn.Parameter(
            torch.full((cfg.small.spatial_keypoints, 1, 1), math.log(10.0))
        )
        self.softmax = SpatialSoftmax()
        self.out_dim = 2 * cfg.small.spatial_keypoints

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.float() / 255.0 - 0.5
        return self.softmax(self.stem(x) * self.log_temperature.exp()).flatten(1)


class KeypointEncoder(nn.Module):
    """Keypoints [M, K, 2] (normalised pixel coordinates) -> features [M, 2K]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_frequencies, self.n_keypoints = cfg.small.keypoint_frequencies, cfg.n_keypoints
        self.out_dim = 2 * cfg.n_keypoints * (1 + 2 * self.n_frequencies)
        self.register_buffer(
            "frequencies", math.pi * 2.0 ** torch.arange(self.n_frequencies), persistent=False
        )

    def forward(self, keypoints: torch.Tensor) -> torch.Tensor:
        x = keypoints.float().flatten(1)
        if not self.n_frequencies:
            return x
        phase = (x[..., None] * self.frequencies).flatten(1)
        return torch.cat([x, phase.sin(), phase.cos()], dim=1)

    def per_point(self, features: torch.Tensor) -> torch.Tensor:
        """features [M, F] -> each keypoint's own features [M, K, F / K]."""
        m, k = len(features), self.n_keypoints
        f = self.n_frequencies
        parts = [features[:, : 2 * k].reshape(m, k, 2)]
        if f:  # [M, sin/cos, K, 2, F] -> [M, K, 2 * 2 * F] (explicit sizes: M may be 0)
            rest = features[:, 2 * k :].reshape(m, 2, k, 2, f)
            parts.append(rest.permute(0, 2, 1, 3, 4).reshape(m, k, 4 * f))
        return torch.cat(parts, dim=-1)


RAY_CHANNELS = 6  # Plücker (d, m): icwm.envs.raymap
JACOBIAN_CHANNELS = 6  # [3, 2] in-context Jacobian per keypoint: icwm.models.calibration


def read_rays(rays: torch.Tensor, points: torch.Tensor, align_corners: bool) -> torch.Tensor:
    """Ray maps [M, 6, H, W] read at image points [M, K, 2] ((x, y) in [-1, 1]) -> [M, K, 6]
    (bilinear; points off the image read the nearest border ray)."""
    grid = points.to(rays.dtype)[:, :, None, :]  # [M, K, 1, 2]
    out = F.grid_sample(rays, grid, mode="bilinear", padding_mode="border",
                        align_corners=align_corners)  # fmt: skip
    return out[..., 0].transpose(1, 2)


class ObsEncoder(nn.Module):
    """obs [M, ...] -> (features [M, F], tokens [M, tokens_per_image, d_model]).

    ``features`` are the low-dimensional localisation (spatial-softmax keypoints or the
    given keypoints); fused clips use them directly, tokens feed the transformer.

    exp_ray: the token MLP also reads the camera's ray map [M, 6, H, W] at each of the K
    image keypoints, i.e. the world-frame ray (d, m) every keypoint lies on [M, K, 6]. The
    map enters after the spatial softmax, not as extra stem channels: the softmax emits only
    (x, y) per keypoint, so ray channels in the stem could move keypoints but not pass the
    geometry on; and a frozen stem's features are computed once, without any map. Reading
    the map at the keypoints needs no parameters beyond the wider first layer (6K x hidden).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = RGBEncoder(cfg) if cfg.obs_mode == "rgb" else KeypointEncoder(cfg)
        self.feature_dim = self.backbone.out_dim
        self.frozen = cfg.small.freeze_image_encoder
        if self.frozen:
            self.backbone.requires_grad_(False)
        self.per_keypoint = cfg.obs_mode == "keypoints" and cfg.small.keypoint_tokens
        # exp_ray reads its camera's true rays; ray_estimate models read predicted ones
        self.reads_rays = cfg.variant == "exp_ray" or cfg.small.ray_estimate
        self.reads_jacobian = cfg.small.context_jacobian  # every variant: equal parameters
        self.n_points = cfg.small.spatial_keypoints if cfg.obs_mode == "rgb" else cfg.n_keypoints
        per_point_in = RAY_CHANNELS * self.reads_rays + JACOBIAN_CHANNELS * self.reads_jacobian
        n_in = self.feature_dim + per_point_in * self.n_points
        n_out = cfg.image_tokens * cfg.small.d_model
        if self.per_keypoint:  # one token per keypoint from its own features
            n_in = self.feature_dim // cfg.n_keypoints + per_point_in
            n_out = cfg.small.d_model
            self.keypoint_index = nn.Parameter(
                0.02 * torch.randn(cfg.n_keypoints, cfg.small.d_model)
            )
        self.to_tokens = nn.Sequential(
            nn.Linear(n_in, cfg.small.keypoint_hidden),
            nn.GELU(),
            nn.Linear(cfg.small.keypoint_hidden, n_out),
        )

    def check(self, obs: torch.Tensor, what: str) -> None:
        cfg = self.cfg
        if cfg.obs_mode == "rgb":
            expected = (3, cfg.image_size, cfg.image_size)
        else:
            expected = (cfg.n_keypoints, 2)
        if tuple(obs.shape[-len(expected) :]) != expected:
            raise ValueError(
                f"{what} has shape {tuple(obs.shape)}, expected [..., "
                f"{', '.join(map(str, expected))}] for obs_mode={cfg.obs_mode!r}"
            )

    def check_features(self, features: torch.Tensor, what: str) -> None:
        """Precomputed features [..., F] are only for a frozen encoder (``frame_features``)."""
        if not self.frozen:
            raise ValueError(
                f"{what}: precomputed features need a frozen image encoder "
                "(freeze_image_encoder); this one trains, so it must see the images"
            )
        if features.shape[-1:] != (self.feature_dim,) or not features.is_floating_point():
            raise ValueError(
                f"{what} has shape {tuple(features.shape)} ({features.dtype}), expected "
                f"float [..., {self.feature_dim}] (ObsEncoder.frame_features)"
            )

    @torch.no_grad()
    def frame_features(self, frames: np.ndarray, batch: int = 256) -> np.ndarray:
        """Frozen encoder: frames [L, H, W, 3] uint8 -> features [L, F] float32 (numpy),
        which ``forward(features=...)`` takes instead of the images (training computes them
        once: ``icwm.train.features``)."""
        if not self.frozen:
            raise ValueError("frame_features is for a frozen encoder (freeze_image_encoder)")
        device = next(self.to_tokens.parameters()).device
        out = np.zeros((len(frames), self.feature_dim), np.float32)
        for i in tqdm(range(0, len(frames), batch), desc="encode frames", leave=False):
            x = torch.from_numpy(np.ascontiguousarray(np.moveaxis(frames[i : i + batch], -1, -3)))
            out[i : i + batch] = self.backbone(x.to(device)).float().cpu().numpy()
        return out

    def rays_at_points(self, features: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        """features [M, F], ray maps [M, 6, H, W] -> the ray of each keypoint [M, K, 6]."""
        m = len(features)
        if rays.ndim != 4 or rays.shape[:2] != (m, RAY_CHANNELS):
            raise ValueError(
                f"ray_map has shape {tuple(rays.shape)}, expected [{m}, {RAY_CHANNELS}, H, W] "
                "(icwm.envs.raymap.ray_map of each image's camera)"
            )
        points = features[:, : 2 * self.n_points].reshape(m, self.n_points, 2)
        # Spatial softmax: -1 and 1 are the centres of the first and last columns; given
        # keypoints (icwm.envs.camera): -1 and 1 are the image's edges.
        return read_rays(rays.float(), points, align_corners=self.cfg.obs_mode == "rgb")

    def checked_jacobian(self, jacobian: torch.Tensor | None, features: torch.Tensor):
        """[M, K, 6] in the features' dtype; zeros for None."""
        shape = (len(features), self.n_points, JACOBIAN_CHANNELS)
        if jacobian is None:
            return features.new_zeros(shape)
        if tuple(jacobian.shape) != shape:
            raise ValueError(
                f"jacobian has shape {tuple(jacobian.shape)}, expected {list(shape)} "
                "(icwm.models.calibration.context_jacobian)"
            )
        return jacobian.to(features.dtype)

    def encode(
        self, obs: torch.Tensor | None = None, features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Images or keypoints ``obs`` [M, ...], or a frozen encoder's precomputed
        ``features`` [M, F] (exactly one of the two) -> features [M, F]."""
        if (obs is None) == (features is None):
            raise ValueError("ObsEncoder takes obs or precomputed features (one of the two)")
        if features is not None:
            self.check_features(features, "features")
            return features
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return self.backbone(obs)

    def tokens(
        self,
        features: torch.Tensor,
        point_rays: torch.Tensor | None = None,
        jacobian: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """features [M, F] -> tokens [M, tokens_per_image, d]. point_rays [M, K, 6]: the
        ray of each keypoint (true or estimated; None reads zeros: a clip's own frames);
        jacobian [M, K, 6] (None reads zeros)."""
        point_feats = []
        if self.reads_rays:
            shape = (len(features), self.n_points, RAY_CHANNELS)
            if point_rays is not None and tuple(point_rays.shape) != shape:
                raise ValueError(
                    f"point_rays has shape {tuple(point_rays.shape)}, expected {list(shape)}"
                )
            zeros = point_rays is None
            point_feats.append(features.new_zeros(shape) if zeros else point_rays.to(features))
        if self.reads_jacobian:
            point_feats.append(self.checked_jacobian(jacobian, features))
        if self.per_keypoint:
            own = torch.cat([self.backbone.per_point(features), *point_feats], dim=-1)
            return self.to_tokens(own) + self.keypoint_index
        x = torch.cat([features, *(p.flatten(1) for p in point_feats)], 1)
        return self.to_tokens(x).view(len(x), self.cfg.image_tokens, self.cfg.small.d_model)

    def forward(
        self, obs: torch.Tensor | None = None, features: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs: images [M, 3, H, W] (uint8) or keypoints [M, K, 2]; or, for a frozen
        encoder, ``features`` [M, F] precomputed by ``frame_features`` instead (exactly one
        of the two) -> (features, tokens). Per-keypoint rays and Jacobians read zeros: what
        a clip's own frames get; the query's come through ``encode`` + ``tokens``
        (``SmallICWM.query_tokens``)."""
        features = self.encode(obs, features)
        return features, self.tokens(features)


class FusedClipEncoder(nn.Module):
    """One clip -> ``clip_tokens`` tokens from [f(o_s), a (Kc x 7 flat), f(o_e), f(o_e)-f(o_s)]
    (and, with ``clip_bilinear``, sum_t a_t[:6] (outer) (f(o_e) - f(o_s))).

    Seeing start, action and end together lets one MLP compute how the action moved the
    image: the signal that identifies the viewpoint. The paper's three separate tokens
    leave that pairing to attention, which stayed on the no-information plateau here.
    """

    def __init__(self, cfg: ModelConfig, feature_dim: int):
        super().__init__()
        self.cfg = cfg
        n_in = feature_dim * (3 if cfg.small.clip_delta else 2) + cfg.clip_steps * ACTION_DIM
        n_in += MOTION_DIM * feature_dim if cfg.small.clip_bilinear else 0
        hidden = 2 * cfg.small.d_model
        self.mlp = nn.Sequential(
            nn.Linear(n_in, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, cfg.small.clip_tokens * cfg.small.d_model),
        )

    def forward(
        self, start: torch.Tensor, actions: torch.Tensor, end: torch.Tensor
    ) -> torch.Tensor:
        """start, end: [M, F] features; actions [M, Kc, 7] -> [M, clip_tokens, d]."""
        parts = [start, actions.flatten(1), end]
        if self.cfg.small.clip_delta:
            parts.append(end - start)
        if self.cfg.small.clip_bilinear:  # [M, 6, 1] * [M, 1, F]: motion commanded x motion seen
            moved = actions[..., :MOTION_DIM].sum(1)
            parts.append((moved[:, :, None] * (end - start)[:, None, :]).flatten(1))
        out = self.mlp(torch.cat(parts, dim=-1))
        return out.view(len(start), self.cfg.small.clip_tokens, self.cfg.small.d_model)


class ActionEmbedding(nn.Module):
    """Separate layout: a clip's actions [M, Kc, 7] -> one token [M, 1, d]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(cfg.clip_steps * ACTION_DIM, cfg.small.d_model),
            nn.GELU(),
            nn.Linear(cfg.small.d_model, cfg.small.d_model),
        )

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        return self.mlp(actions.flatten(1))[:, None]
