"""Evaluation CPU with images rendered every step (the baseline) against rendered only
when read (``TabletopBackend.lazy_images``, the default), the same episodes in this process.

On a CPU rendering is nearly all of a tabletop step (~5.5 ms a 64 px frame), and an
evaluation reads one frame each time it replans (every 2-5 steps) and probing one per
clip of 5 steps.
Both runs must give the same records (success and steps of every episode); the script
says so, or exits 1. Without --checkpoint an untrained RGB model of the quickstart's size
runs to the step limit, so the act/probe mix differs from a trained policy's; with one,
the figures are those of that checkpoint's evaluation. Timings are noisy when other jobs
share the cores.

    python benchmarks/bench_lazy_images.py [--episodes 3] [--checkpoint RUN_DIR]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

from icwm.eval.backend import TabletopBackend
from icwm.eval.config import EvalConfig
from icwm.eval.harness import run_evaluation
from icwm.eval.results import ResultStore


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def untrained_policy():
    import torch

    from icwm.models import ModelConfig, build_model
    from icwm.policy.icwm_policy import ModelPolicy
    from icwm.tokenizers.binning import BinningTokenizer

    torch.manual_seed(0)
    tok = BinningTokenizer(time_horizon=5, action_dim=7, normalizer=None, n_bins=256)
    cfg = ModelConfig(variant="icwm", obs_mode="rgb", image_size=64, max_action_tokens=35)
    return ModelPolicy(build_model(cfg, tok).eval(), tok)


def measure(name: str, cfg: EvalConfig, policy) -> tuple[float, list]:
    w0, c0 = time.perf_counter(), cpu_s()
    path = run_evaluation(cfg, show_progress=False, policy=policy)
    wall, cpu = time.perf_counter() - w0, cpu_s() - c0
    recs = sorted(ResultStore(path).records(), key=lambda r: (r.azimuth_deg, r.episode))
    steps = sum(r.steps for r in recs)
    print(f"{name:<28} {len(recs):>3} episodes {steps:>5} steps  wall {wall:6.1f} s  "
          f"CPU {cpu:6.1f} s  {1e3 * cpu / steps:5.1f} ms CPU a step  "
          f"success {sum(r.success for r in recs)}", flush=True)  # fmt: skip
    return cpu, [(r.azimuth_deg, r.episode, r.success, r.steps, r.error) for r in recs]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3, help="per azimuth")
    ap.add_argument("--azimuths", default="30,135,225")
    ap.add_argument("--checkpoint", default="", help="a run folder (default: untrained RGB)")
    ap.add_argument("--max-steps", type=int, default=40)
    args = ap.parse_args()
    import torch

    from icwm.policy.loading import load_policy

    torch.set_num_threads(1)
    print(f"cores {os.cpu_count()}; load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; one thread, one process")  # fmt: skip
    policy = load_policy(args.checkpoint) if args.checkpoint else untrained_policy()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs = [("warm-up (not compared)", None), ("frame every step", False),
                ("frames read only (lazy)", True)]  # fmt: skip
        for name, lazy in runs:
            cfg = EvalConfig(
                checkpoint=args.checkpoint or "(in-memory)", suite="reach_red_block",
                azimuths=args.azimuths, episodes=1 if lazy is None else args.episodes, workers=1,
                max_steps=args.max_steps, backend=TabletopBackend(lazy_images=bool(lazy)),
                obs_mode="" if args.checkpoint else "rgb",
                out=str(Path(tmp) / f"{lazy}.jsonl"),
            )  # fmt: skip
            rows[lazy] = measure(name, cfg, policy)
    print(f"load average at the end {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    same = rows[False][1] == rows[True][1]
    print(f"CPU ratio, every step / lazy: x{rows[False][0] / rows[True][0]:.2f}; "
          f"same episodes: {'yes' if same else 'NO'}")  # fmt: skip
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
