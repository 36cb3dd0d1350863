"""In-context calibration: a ridge regression over the clips, read out at the query.

Under one camera, how the image features move is close to linear in the commanded motion,
with a matrix that the viewpoint sets (a least-squares fit of it named the view of 5
random probes every time; ``SmallBackboneConfig.clip_bilinear``). A policy at a view unlike any
training image needs the inverse of that map: which command moves the gripper's image
*this* way. The clips give it in closed form. With clip i's feature motion
``m_i = f(o_e) - f(o_s)`` [F] and summed command ``u_i = sum_t a_t[:6]`` [6], ridge
regression of u on m, in its dual (N x N) form, applied to a query direction q is

    u(q) = U^T (M M^T + lam I)^-1 M q      (M [N, F], U [N, 6])

and the model learns H query directions q_h = D_h f(o_t) + b_h from the query's features
(e.g. "from the gripper's keypoint to the red block's"), so each u(q_h) is the command the
context says would produce that image motion. The H x 6 estimates become one token of the
query part. Nothing here depends on the camera except through the clips, so mv and exp
carry the same (unused) parameters and false context gives a wrong map.
"""

from __future__ import annotations

import torch
from torch import nn

MOTION_DIM = 6  # commanded motion dims of an action (translation + rotation)


class InContextCalibration(nn.Module):
    """(query features, clips' motions) -> one calibration token [B, 1, d]."""

    def __init__(self, feature_dim: int, d_model: int, heads: int, ridge: float):
        super().__init__()
        self.heads, self.feature_dim, self.ridge = heads, feature_dim, ridge
        self.directions = nn.Linear(feature_dim, heads * feature_dim)
        self.to_token = nn.Sequential(
            nn.Linear(heads * MOTION_DIM, d_model), nn.GELU(), nn.Linear(d_model, d_model)
        )

    def estimate(
        self,
        query: torch.Tensor,
        motion: torch.Tensor,
        moves: torch.Tensor,
        valid: torch.Tensor,
    ) -> torch.Tensor:
        """query [B, F], motion [B, N, F], moves [B, N, 6], valid [B, N] -> [B, H, 6]."""
        b, n, _ = motion.shape
        w = valid.to(motion.dtype)[..., None]
        m, u = motion * w, moves * w  # padding clips contribute nothing
        gram = m @ m.transpose(1, 2)  # [B, N, N]
        # ridge relative to the clips' mean squared motion: invariant to the feature scale
        scale = gram.diagonal(dim1=1, dim2=2).sum(-1) / w.sum((1, 2)).clamp(min=1.0)
        eye = torch.eye(n, dtype=motion.dtype, device=motion.device)
        gram = gram + (self.ridge * scale.clamp(min=1e-8))[:, None, None] * eye
        gram = gram + torch.diag_embed(1.0 - w[..., 0])  # keeps padding rows invertible
        q = self.directions(query).view(b, self.heads, self.feature_dim)
        alpha = torch.linalg.solve(gram, m @ q.transpose(1, 2))  # [B, N, H]
        return alpha.transpose(1, 2) @ u  # [B, H, 6]

    def forward(
        self,
        query: torch.Tensor,
        motion: torch.Tensor,
        moves: torch.Tensor,
        valid: torch.Tensor,
    ) -> torch.Tensor:
        """-> the calibration token [B, 1, d]."""
        est = self.estimate(query, motion, moves, valid)
        return self.to_token(est.flatten(1))[:, None]


def clip_motion(
    f_start: torch.Tensor, f_end: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Features [B, N, F] at clip start / end and actions [B, N, Kc, 7] -> (feature motion
    [B, N, F], summed commanded motion [B, N, 6])."""
    return f_end - f_start, actions[..., :MOTION_DIM].sum(2)
