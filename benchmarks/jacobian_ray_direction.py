"""Can the clips' Jacobian give a keypoint's ray in closed form? (issue 17)

For a pinhole camera the image motion of a point per unit of world translation has rows
``a = (f/z)(right - x forward)`` and ``b = (f/z)(down - y forward)`` (x, y the point's
normalised image coordinates), so ``a x b`` points along the ray through the point, for
any camera: a closed-form ray estimate that would not need to extrapolate from the
training views. This script tests that on real clips: for demo frames of a pair of views
with N probe clips each, the in-context Jacobian of every keypoint
(``icwm.models.calibration.context_jacobian``, [3, 2]) gives ``a x b``, and its cosine
with the true ray direction at the query keypoint is printed for the keypoints that move
most (those on the arm).

    python benchmarks/jacobian_ray_direction.py --data runs/diag/dataset \\
        --checkpoint runs/sci-teach/checkpoints/icwm_s0 --n-context 5 16

Measured 2026-12-21 (that checkpoint's frozen encoder, 64 frames per view): one keypoint
(10) gives the ray: N = 16: cosine 0.96 at the seen 90+270 (10 % quantile 0.91), 0.81 at
the unseen 135+225 (0.44); N = 5: 0.72 / 0.59. The other moving keypoints (on the arm's
links, which do not move as the command does) flip sign between samples (10 % quantiles
-0.75 to -0.99). So with 5-16 random probes the closed form is too noisy to stand in for
the true rays, whose errors the policy does not tolerate (docs/science.md).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from icwm.envs.psi import camera_rig
from icwm.models.calibration import context_jacobian
from icwm.train.checkpoint import load_model
from ray_estimate_error import frames


def ray_cosines(model, batch: dict, ridge: float) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (cosine of a x b with the true ray direction [B, K], |J| per keypoint [B, K])."""
    with torch.no_grad():
        features = model.obs_encoder.encode(torch.as_tensor(batch["query_obs"])).float()
        cache = model.encode_context(batch)
        k = model.obs_encoder.n_points
        jac = context_jacobian(
            cache.clip_motion.float(), cache.clip_moves.float(), cache.clip_valid, k, ridge
        ).view(-1, k, 3, 2)
        true = model.obs_encoder.rays_at_points(features, torch.as_tensor(batch["ray_map"]))
    normal = torch.linalg.cross(jac[..., 0], jac[..., 1])
    direction = normal / normal.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    return (direction * true[..., :3]).sum(-1), jac.flatten(2).norm(dim=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset with the views rendered")
    ap.add_argument("--checkpoint", type=Path, required=True, help="an icwm checkpoint")
    ap.add_argument("--n-context", type=int, nargs="+", default=[5, 16])
    ap.add_argument("--seen", type=float, nargs=2, default=[90.0, 270.0])
    ap.add_argument("--unseen", type=float, nargs=2, default=[135.0, 225.0])
    ap.add_argument("--per-view", type=int, default=64)
    ap.add_argument("--keypoints", type=int, default=4, help="the most-moving ones shown")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    model, _, cfg = load_model(args.checkpoint)
    model.eval()
    if model.variant != "icwm":
        raise SystemExit(f"{args.checkpoint} is a {model.variant} model: it reads no clips")
    for n in args.n_context:
        data_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, n_context=n))
        for label, azimuths in (("seen", args.seen), ("unseen", args.unseen)):
            keys = tuple(psi.key for psi in camera_rig(azimuths))  # the nominal camera
            batch = frames(data_cfg, args.data, keys, args.per_view, args.seed)
            cos, size = ray_cosines(model, batch, cfg.model.small.jacobian_ridge)
            where = "+".join(f"{a:g}" for a in azimuths)
            for k in size.mean(0).argsort(descending=True)[: args.keypoints].tolist():
                print(
                    f"N={n:<2d} {label:6s} {where:8s} keypoint {k:2d} |J| {size[:, k].mean():.2f}"
                    f"  cos(a x b, true ray) mean {cos[:, k].mean():+.2f}"
                    f"  10% quantile {cos[:, k].quantile(0.1):+.2f}"
                )


if __name__ == "__main__":
    main()
