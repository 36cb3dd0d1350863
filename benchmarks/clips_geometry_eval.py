"""Evaluate a science run's icwm checkpoints with the azimuth their clips' geometry gives.

``ray_source="clips_geometry"`` (``icwm.models.clip_geometry``): every step, the TCP
detector finds the tool centre point in the drawn clips' start and end frames, and the
camera azimuth that explains its image motion under the clips' commands replaces the
learned estimate's (elevation, distance and fov stay the estimate's). The policy weights
are the run's own; nothing else changes. This writes, beside the run's own results and
with the pipeline's exact evaluation settings (``icwm.pipeline.steps.eval_config``):

    results/icwm_sK_clips_geometry.jsonl            the eval azimuths, nominal camera
    results/icwm_sK_clips_geometry_<ablation>.jsonl the context ablations
    results/shifts/icwm_sK_clips_geometry@<shift>.jsonl

    icwm train tcp-detector --dataset runs/sci-nc/dataset --out runs/sci-nc/tcp_detector
    python benchmarks/clips_geometry_eval.py --run-dir runs/sci-nc --preset science-camera \\
        --tcp-detector runs/sci-nc/tcp_detector --seeds 0 1 2

Resumable: each results file appends and skips the episodes it already holds.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dir", type=Path, required=True)
    ap.add_argument("--preset", default="science-camera")
    ap.add_argument("--tcp-detector", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--no-ablations", action="store_true")
    ap.add_argument("--no-shifts", action="store_true")
    args = ap.parse_args()

    from icwm.eval.harness import run_evaluation
    from icwm.pipeline.presets import PRESETS
    from icwm.pipeline.steps import Layout, eval_config

    if args.preset not in PRESETS:
        raise SystemExit(f"unknown preset {args.preset!r}; valid: {', '.join(sorted(PRESETS))}")
    cfg = dataclasses.replace(PRESETS[args.preset], out=str(args.run_dir))
    lay = Layout(args.run_dir)
    evals = [("none", None)]
    evals += [] if args.no_ablations else [(a, None) for a in cfg.eval.ablations]
    evals += [] if args.no_shifts else [("none", s) for s in cfg.eval.shifts]
    for seed in args.seeds:
        run = f"icwm_s{seed}"
        for ablation, shift in evals:
            base = eval_config(cfg, lay, "icwm", ablation, run, shift)
            out = Path(base.out)
            name = f"{run}_clips_geometry"
            stem = out.stem.replace(run, name, 1)
            e_cfg = dataclasses.replace(
                base, ray_source="clips_geometry", tcp_detector=str(args.tcp_detector),
                label="icwm_clips_geometry", out=str(out.with_name(stem + out.suffix)),
                workers=args.workers,
            )  # fmt: skip
            print(f"{run} {ablation} {shift or ''} -> {e_cfg.out}", flush=True)
            run_evaluation(e_cfg)


if __name__ == "__main__":
    main()
