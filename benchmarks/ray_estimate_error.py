"""How well do ``ray_estimate`` checkpoints estimate their camera's rays? (issue 17)

For each checkpoint (trained with ``--train.model.small.ray-estimate``), demo frames of a
pair of views are read with their probe-pool context, and the estimate's mean squared
error against the true per-keypoint rays is printed: with the view's own clips, with none
(the no-context ablation) and with the other view's clips (false context), beside the
rays' own variance over the batch (what predicting their mean would score). mv reads no
clips, so it has only the first.

The run's dataset has demo renders and probe pools at the training views only; render the
views to test into a copy first (the stored settings must match the run's):

    cp -a runs/sci-ray/dataset runs/diag/dataset
    icwm data render --path runs/diag/dataset --azimuths 135,225 --image-size 64 \
        --episode-stride 25
    icwm data probe --path runs/diag/dataset --azimuths 135,225 --n-probes 1000 \
        --probes-per-scene 5 --image-size 64 --modes rgb --task reach_red_block
    python benchmarks/ray_estimate_error.py --data runs/diag/dataset \
        --checkpoints runs/sci-ray/checkpoints/mv_s0 runs/sci-ray/checkpoints/icwm_s0

For a checkpoint trained with ``--train.model.small.ray-estimate-form camera`` it also
prints the estimated azimuth's mean absolute error and the mean estimated elevation (the
frames are at the nominal 35 degrees).

With ``--n-context 1 5 16`` the same frames are read with that many clips each (icwm's
estimate pools them by a mean, so any N works; mv reads none whatever N says).
Seed 0 of the teacher recipe (``runs/sci-teach``, trained with N = 5), unseen 135+225:
N = 1 / 2 / 5 / 10 / 16 clips: 0.038 / 0.030 / 0.016 / 0.010 / 0.0085 (seen 90+270: 0.016
/ 0.012 / 0.0066 / 0.0047 / 0.0041).

The noisy_camera checkpoints (``icwm run --preset science-camera``, 3 seeds, 2026-12-23,
load 3-6), azimuth error at seen 90+270 / unseen 135+225: mv 14.5 / 24.3, 13.9 / 23.7,
13.5 / 24.0 deg; icwm (5 clips, as trained) 7.7 / 13.4, 8.0 / 11.9, 8.1 / 11.9; the same
icwm read with 16 clips 5.4 / 10.7, 5.4 / 10.2, 5.1 / 10.4. At 135 / 225 the estimated
elevation is 38 (icwm) and 40 (mv) degrees against the true 35.

Measured 2026-12-21 (seed 0 of `icwm run --preset science --train.model.small.ray-estimate`,
64 frames per view): seen 90+270: mv 0.021, icwm 0.011 (none 0.017, other view 0.045),
variance 0.124; unseen 135+225: mv 0.052, icwm 0.024 (none 0.044, other view 0.030),
variance 0.067.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from icwm.data.dataset import DemoDataset, collate
from icwm.envs.psi import camera_rig
from icwm.train.batches import RayMapCollate
from icwm.train.checkpoint import load_model


def frames(cfg, data: Path, keys: tuple[str, ...], per_view: int, seed: int) -> dict:
    """A collated batch of ``per_view`` samples of each view, with ray maps."""
    rows, psis = [], {}
    for key in keys:
        ds = DemoDataset(dataclasses.replace(cfg.data, path=str(data), views=(key,)))
        psis |= ds.psis
        pick = np.random.default_rng(seed).choice(len(ds), min(per_view, len(ds)), replace=False)
        rows += [ds[int(i)] for i in pick]
    return RayMapCollate(collate, psis, cfg.model.image_size)(rows)


def ray_errors(model, batch: dict, shift: int) -> dict[str, float]:
    """{context: ray MSE}; "other view" rolls the clips by ``shift`` rows (one view's)."""
    cases = {"own": batch}
    if model.variant == "icwm":
        ctx = [k for k in batch if k.startswith("context_")]
        cases["none"] = {**batch, **{k: torch.as_tensor(batch[k])[:, :0] for k in ctx}}
        cases["other view"] = {
            **batch, **{k: torch.roll(torch.as_tensor(batch[k]), shift, 0) for k in ctx}
        }  # fmt: skip
    out = {}
    with torch.no_grad():
        for name, b in cases.items():
            extras: dict = {}
            model(b, extras=extras)
            if "ray_loss" not in extras:
                raise SystemExit("not a ray_estimate checkpoint (--train.model.small.ray-estimate)")
            out[name] = float(extras["ray_loss"])
    return out


def camera_error(model, batch: dict, azimuths: list[float]) -> str:
    """For a ``ray_estimate_form="camera"`` checkpoint: the mean absolute error of its
    estimated azimuth (and its signed mean per view) and the mean estimated elevation with
    its own clips, in degrees ("" for the rays form)."""
    from icwm.models.ray_estimate import decode_camera

    est = model.ray_estimator
    if est.form != "camera":
        return ""
    with torch.no_grad():
        f = model.obs_encoder.encode(torch.as_tensor(batch["query_obs"])).float()
        ctx = model.encode_context(batch) if model.variant == "icwm" else None
        clips = () if ctx is None else (ctx.clip_motion, ctx.clip_moves, ctx.clip_valid)
        cam = decode_camera(est.raw(f, *clips))
    true_az = torch.tensor(np.repeat(azimuths, len(f) // len(azimuths)))
    az = torch.rad2deg(cam["azimuth"])
    signed = (az - true_az + 180.0) % 360.0 - 180.0  # estimate - truth, in (-180, 180]
    per_view = ", ".join(
        f"{a:g}: {float(signed[true_az == a].mean()):+.1f}" for a in azimuths
    )  # the sign says which way it leans (e.g. toward the nearest training azimuth)
    el = torch.rad2deg(cam["elevation"])
    return (
        f"; azimuth error {float(signed.abs().mean()):.1f} deg (signed mean per view "
        f"{per_view}), elevation {float(el.mean()):.1f} deg"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset with the views rendered")
    ap.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    ap.add_argument("--seen", type=float, nargs=2, default=[90.0, 270.0])
    ap.add_argument("--unseen", type=float, nargs=2, default=[135.0, 225.0])
    ap.add_argument("--per-view", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--n-context", type=int, nargs="+", default=None,
        help="clips per sample to test (default: what the checkpoint trained with)",
    )  # fmt: skip
    args = ap.parse_args()
    for path in args.checkpoints:
        model, _, cfg = load_model(path)
        model.eval()
        for n in args.n_context or [cfg.data.n_context]:
            data_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, n_context=n))
            for label, azimuths in (("seen", args.seen), ("unseen", args.unseen)):
                keys = tuple(psi.key for psi in camera_rig(azimuths))  # the nominal camera
                batch = frames(data_cfg, args.data, keys, args.per_view, args.seed)
                errors = ray_errors(model, batch, shift=args.per_view)
                with torch.no_grad():
                    f = model.obs_encoder.encode(torch.as_tensor(batch["query_obs"]))
                    true = model.obs_encoder.rays_at_points(f, torch.as_tensor(batch["ray_map"]))
                variance = float(((true - true.mean(0)) ** 2).mean())
                shown = ", ".join(f"{k} {v:.4f}" for k, v in errors.items())
                where = "+".join(f"{a:g}" for a in azimuths)
                print(
                    f"{path.name:12s} N={n:<2d} {label:6s} {where:8s} ray MSE {shown} "
                    f"(variance {variance:.4f}){camera_error(model, batch, azimuths)}",
                    flush=True,  # a line per row as it comes, also into a file
                )


if __name__ == "__main__":
    main()
