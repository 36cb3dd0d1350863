"""Train and evaluate one more variant (e.g. exp_ray) on a finished science run's data,
with exactly the configs the pipeline builds for its own variants (same data, steps,
evaluation at the nominal camera and at every shift), into the same run folder.

    python scripts/science_extra_variant.py --variant exp_ray --seeds 0 1 2

Results land in <out>/results/<variant>_s<seed>.jsonl and results/shifts/; no stage
markers are written, so ``icwm run --preset science`` does not see them (its report
covers train.variants only); docs/science.md reads them directly.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from icwm.pipeline.presets import PRESETS
from icwm.pipeline.steps import Layout, eval_config, evaluate, train, train_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="exp_ray")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--out", default="runs/science")
    args = ap.parse_args()
    base = PRESETS["science"]
    variants = (*base.train.variants, args.variant)
    cfg = dataclasses.replace(
        base, out=args.out, train=dataclasses.replace(base.train, variants=variants)
    )
    lay = Layout(Path(cfg.out))
    for seed in args.seeds:
        run = f"{args.variant}_s{seed}"
        t_cfg = train_config(cfg, lay, args.variant, seed)
        if not (Path(t_cfg.out) / "checkpoints" / f"step_{t_cfg.steps:08d}").is_dir():
            train(t_cfg, 1)
        evaluate(eval_config(cfg, lay, args.variant, "none", run))
        for shift in cfg.eval.shifts:
            evaluate(eval_config(cfg, lay, args.variant, "none", run, shift))


if __name__ == "__main__":
    main()
