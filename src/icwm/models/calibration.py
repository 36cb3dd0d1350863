"""In-context calibration: ridge regressions over the clips, read out at the query.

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

The forward direction, fit per keypoint (``context_jacobian``), is what exp_ray's ray maps
give from the camera's metadata: how each keypoint's image position relates to the world.
Measured from the robot's own motion it needs no metadata (``SmallBackboneConfig.
context_jacobian``).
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


TRANSLATION_DIM = 3  # the commanded translation (dx, dy, dz) a keypoint's motion is fit on
# The fitted image motion per unit of summed command is ~0.1 (64 px, probe actions of the
# science preset, measured 2026-12-16); scaled so it enters the MLP at about unit size.
JACOBIAN_SCALE = 10.0


def context_jacobian(
    motion: torch.Tensor, moves: torch.Tensor, valid: torch.Tensor, n_points: int, ridge: float
) -> torch.Tensor:
    """The in-context Jacobian of each image keypoint.

    motion [B, N, F] (the clips' feature motions; the first 2K features are the K keypoints'
    (x, y)), moves [B, N, 6] (summed commands), valid [B, N] -> [B, K, 6]: for keypoint k the
    ridge fit J_k [3, 2] of its image motion on the commanded translation,

        J = (U^T U + lam I)^-1 U^T M_k     (U [N, 3], M_k [N, 2]),

    flattened and scaled by ``JACOBIAN_SCALE``. lam is ``ridge`` times the clips' mean
    squared command, so the fit does not depend on the command's units. A keypoint on the
    gripper gets how this camera sees the robot move; one on a resting object gets ~0; no
    valid clip gives exactly 0 (what mv, exp and the no-context ablation read).
    """
    b, n, _ = motion.shape
    w = valid.to(motion.dtype)[..., None]  # padding clips contribute nothing
    u = moves[..., :TRANSLATION_DIM] * w  # [B, N, 3]
    m = motion[..., : 2 * n_points] * w  # [B, N, 2K]
    count = w.sum((1, 2)).clamp(min=1.0)
    lam = ridge * (u.square().sum((1, 2)) / count).clamp(min=1e-8)  # [B]
    eye = torch.eye(TRANSLATION_DIM, dtype=motion.dtype, device=motion.device)
    gram = u.transpose(1, 2) @ u + lam[:, None, None] * eye  # [B, 3, 3]
    jac = torch.linalg.solve(gram, u.transpose(1, 2) @ m)  # [B, 3, 2K]
    jac = jac.view(b, TRANSLATION_DIM, n_points, 2).permute(0, 2, 1, 3)  # [B, K, 3, 2]
    return JACOBIAN_SCALE * jac.reshape(b, n_points, 2 * TRANSLATION_DIM)
