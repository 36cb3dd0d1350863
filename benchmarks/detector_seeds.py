"""How much does icwm_geo's result depend on the TCP detector it reads? (issue 17)

Trains more TCP detectors on a finished pipeline run's own data (the preset's settings,
another seed), then evaluates the run's icwm checkpoints through each one, with the
pipeline's own eval configs (``icwm.pipeline.jobs.eval_config``; only ``tcp_detector``
and ``out`` replaced), on the main suite and at one shifted camera. Prints one row per
detector, the run's own first, then all of them pooled (Wilson 95 %).

    icwm run --preset science-geometry --out /work/runs/sgeo-fresh
    python benchmarks/detector_seeds.py --run /work/runs/sgeo-fresh --seeds 1 2 \\
        --shift distance 1.0
    # and which part of the camera reading matters there (the preset reads "camera")
    python benchmarks/detector_seeds.py --run /work/runs/sgeo-fresh --seeds 1 \\
        --shift-reads azimuth view

    # the pool read twice (the preset's reading since 2026-12-24), and zoomed detectors
    python benchmarks/detector_seeds.py --run /work/runs/sgeo-fresh --seeds 1 2 \
        --outliers 3 --out /work/runs/detseeds
    python benchmarks/detector_seeds.py --run /work/runs/sgeo-fresh --seeds 0 1 2 \
        --zoom 1.25 --no-own --out /work/runs/detzoom

Detectors go to ``<out>/det_s<seed>_t<threads>[_z<zoom>]``, results to
``<that>/results`` (``_outliers<F>`` in the names of a second reading's; the run's own
detector read that way goes to ``<out>/own``); both resume (a finished detector or
results file is kept). Measured 2026-12-24 in docs/science.md ("The preset in 48
minutes", "The detector at close range").
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def _rate(records: list) -> str:
    from icwm.eval.stats import rate

    return rate(sum(bool(r.success) for r in records), len(records)).pct_ci()


def _read(path: Path) -> list:
    from icwm.eval.results import iter_records

    return list(iter_records([path])) if path.exists() else []


def _evaluate(a, cfg, lay, icwm_runs, shift, det: Path, where: Path, tag: str) -> dict:
    """The run's icwm checkpoints through detector ``det`` on the main suite and at the
    shifted camera, results under ``where``/results (kept if there); their paths."""
    from icwm.pipeline.jobs import eval_config
    from icwm.pipeline.steps import evaluate

    files = {"main": [], "shift": []}
    for run in icwm_runs:
        for part, s in (("main", None), ("shift", shift)):
            e = eval_config(cfg, lay, "icwm", "none", run, s, True)
            path = where / "results" / f"{run}_{part}{tag}.jsonl"
            files[part].append(path)
            if not a.report_only and not path.exists():
                evaluate(dataclasses.replace(
                    e, tcp_detector=str(det), out=str(path), geometry_outliers=a.outliers
                ))  # fmt: skip
    return files


def main() -> None:
    from icwm.pipeline.jobs import eval_config
    from icwm.pipeline.layout import GEO_SUFFIX, Layout, runs
    from icwm.pipeline.presets import PRESETS
    from icwm.pipeline.steps import evaluate
    from icwm.train.tcp_detector import TcpDetectorConfig, train_tcp_detector

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a finished run folder of --preset")
    p.add_argument("--preset", default="science-geometry", help="the preset it was run with")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2], help="detector seeds")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the detectors")
    p.add_argument("--zoom", type=float, default=1.0, help="zoom augmentation (1: none)")
    p.add_argument(
        "--outliers", type=float, default=0.0,
        help="read the clips again without those this many medians off (0: once)",
    )  # fmt: skip
    p.add_argument("--no-own", action="store_true", help="leave out the run's own detector")
    p.add_argument("--shift", nargs=2, default=["distance", "1.0"], metavar=("AXIS", "VALUE"))
    p.add_argument(
        "--shift-reads",
        nargs="*",
        default=[],
        choices=("azimuth", "view", "camera"),
        help="more readings of the pool at the shifted camera (a column each)",
    )
    p.add_argument("--out", default="", help="default: <run>/detector_seeds")
    p.add_argument("--report-only", action="store_true", help="print, train nothing")
    a = p.parse_args()
    root = Path(a.run)
    cfg = dataclasses.replace(PRESETS[a.preset], out=str(root))
    lay, out = Layout(root), Path(a.out or root / "detector_seeds")
    shift = (a.shift[0], float(a.shift[1]))
    icwm_runs = [run for v, _, run in runs(cfg) if v == "icwm"]
    own = {"main": [lay.results(r + GEO_SUFFIX) for r in icwm_runs],
           "shift": [lay.shift_results(r + GEO_SUFFIX, *shift) for r in icwm_runs]}  # fmt: skip
    tag = f"_outliers{a.outliers:g}" if a.outliers else ""  # the reading, in file names
    rows, dets = {}, {}
    if not a.no_own:
        name = f"{lay.tcp_detector} (the run's){tag}"
        if a.outliers:  # the run's files read once: its detector read twice, here
            own = _evaluate(a, cfg, lay, icwm_runs, shift, lay.tcp_detector, out / "own", tag)
        rows[name], dets[name] = own, (lay.tcp_detector, out / "own")
    for seed in a.seeds:
        det = out / (f"det_s{seed}_t{a.threads}" + (f"_z{a.zoom:g}" if a.zoom != 1 else ""))
        if not a.report_only and not (det / "tcp_detector.json").exists():
            train_tcp_detector(
                TcpDetectorConfig(
                    dataset=str(lay.dataset), out=str(det), probe_datasets=(str(lay.tcp_probes),),
                    image_size=cfg.data.render.image_size, steps=cfg.train.tcp_detector_steps,
                    threads=a.threads, seed=seed, zoom=a.zoom,
                )
            )  # fmt: skip
        rows[str(det) + tag] = _evaluate(a, cfg, lay, icwm_runs, shift, det, det, tag)
        dets[str(det) + tag] = (det, det)
    for name, (det, where) in dets.items():  # the other readings at the shifted camera
        for reads in a.shift_reads:
            rows[name][reads] = []
            for run in icwm_runs:
                e = eval_config(cfg, lay, "icwm", "none", run, shift, True)
                path = where / "results" / f"{run}_shift_{reads}{tag}.jsonl"
                rows[name][reads].append(path)
                if not a.report_only and not path.exists():
                    e = dataclasses.replace(
                        e, label=f"{e.label}_{reads}", geometry_reads=reads,
                        geometry_outliers=a.outliers,
                    )  # fmt: skip
                    evaluate(dataclasses.replace(e, tcp_detector=str(det), out=str(path)))
    axis, value = shift
    reading = cfg.eval.icwm_geo_reads
    extra = "".join(f" {axis} = {value:g}, {r} |" for r in a.shift_reads)
    print(f"| detector | unseen | seen | {axis} = {value:g} ({reading}) |{extra}")
    print("|---|---|---|---|" + "---|" * len(a.shift_reads))
    pooled = {"unseen": [], "shift": []}
    for name, files in rows.items():
        main = [r for f in files["main"] for r in _read(f)]
        unseen = [r for r in main if r.split == "unseen"]
        moved = [r for f in files["shift"] for r in _read(f)]
        pooled["unseen"] += unseen
        pooled["shift"] += moved
        seen = [r for r in main if r.split == "seen"]
        more = "".join(
            f" {_rate([r for f in files[x] for r in _read(f)])} |" for x in a.shift_reads
        )
        print(f"| {name} | {_rate(unseen)} | {_rate(seen)} | {_rate(moved)} |{more}")
    print(f"| all | {_rate(pooled['unseen'])} | - | {_rate(pooled['shift'])} |")


if __name__ == "__main__":
    main()
