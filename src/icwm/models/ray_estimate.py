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
"""

from __future__ import annotations

import torch
from torch import nn

from icwm.models.calibration import MOTION_DIM, TRANSLATION_DIM
from icwm.models.encoders import RAY_CHANNELS


class RayEstimator(nn.Module):
    """(query features [B, F], clips' motion [B, N, F] / moves [B, N, 6] / valid [B, N])
    -> per-keypoint rays [B, K, 6] of the query camera."""

    def __init__(self, feature_dim: int, n_points: int, hidden: int):
        super().__init__()
        self.n_points, self.hidden = n_points, hidden
        point_dims = 2 * n_points
        self.clip_mlp = nn.Sequential(
            nn.Linear(point_dims + MOTION_DIM + TRANSLATION_DIM * point_dims, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
        )
        self.head = nn.Sequential(
            nn.Linear(feature_dim + hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, RAY_CHANNELS * n_points),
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
    ) -> torch.Tensor:
        """query features [B, F]; the clips' tensors, or None for a model without clips."""
        if motion is None:
            summary = query.new_zeros(len(query), self.hidden)
        else:
            summary = self.pool_clips(motion.to(query.dtype), moves.to(query.dtype), valid)
        rays = self.head(torch.cat([query, summary], dim=-1))
        return rays.view(len(query), self.n_points, RAY_CHANNELS)
