"""Scripted-expert success per tabletop task over seeded episodes (issue 2: >= 95 % each).

    python benchmarks/expert_success.py [--tasks all] [--seeds 100] [--first-seed 0]
        [--morphology] [--link-scale 0.8] [--spacer 0.04] [--workers 1]

Prints one row per task: success %, mean control steps of the successful episodes, and
the seeds that failed (to replay them). ``--morphology`` runs the changed-morphology
families instead (link_scale 0.9/0.8/0.7, spacers 0.02/0.04/0.08 m; default 20 seeds
each); ``--link-scale``/``--spacer`` run one configuration. Keypoint observations (no
rendering): the experts read privileged state only, so images would not change a thing.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np

MORPHOLOGIES = (
    ("link 0.9", 0.9, 0.0),
    ("link 0.8", 0.8, 0.0),
    ("link 0.7", 0.7, 0.0),
    ("spacer 20mm", 1.0, 0.02),
    ("spacer 40mm", 1.0, 0.04),
    ("spacer 80mm", 1.0, 0.08),
)


def run_task(args: tuple[str, float, float, list[int]]) -> tuple[str, list[bool], list[int]]:
    """(task, link_scale, spacer_m, seeds) -> (task, success per seed, steps per seed)."""
    task, link_scale, spacer, seeds = args
    from icwm.envs import make_env
    from icwm.envs.experts import run_expert_episode
    from icwm.envs.psi import Morphology, SystemConfig

    psi = SystemConfig(morphology=Morphology(link_scale=link_scale, spacer_m=spacer))
    env = make_env(task=task, obs_mode="keypoints", psi=psi)
    wins, steps = [], []
    for seed in seeds:
        won, n = run_expert_episode(env, seed)
        wins.append(won)
        steps.append(n)
    env.close()
    return task, wins, steps


def table(
    tasks: tuple[str, ...], link_scale: float, spacer: float, seeds: list[int], workers: int
) -> list[tuple[str, float]]:
    jobs = [(t, link_scale, spacer, seeds) for t in tasks]
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            results = pool.map(run_task, jobs, chunksize=1)
    else:
        results = [run_task(j) for j in jobs]
    print(f"{'task':40s} {'success %':>9s} {'mean steps':>10s}  failed seeds")
    rows = []
    for task, wins, steps in results:
        rate = 100.0 * float(np.mean(wins))
        ok = [s for s, w in zip(steps, wins, strict=True) if w]
        mean = float(np.mean(ok)) if ok else float("nan")
        failed = [s for s, w in zip(seeds, wins, strict=True) if not w]
        print(f"{task:40s} {rate:9.1f} {mean:10.1f}  {failed if failed else ''}")
        rows.append((task, rate))
    worst = min(rows, key=lambda r: r[1])
    print(f"lowest: {worst[0]} {worst[1]:.1f} %")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tasks", default="all", help="suite, task or comma-separated list")
    ap.add_argument(
        "--seeds", type=int, default=None, help="episodes per task (100; 20 with --morphology)"
    )
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--link-scale", type=float, default=1.0)
    ap.add_argument("--spacer", type=float, default=0.0, help="flange spacer in metres")
    ap.add_argument("--morphology", action="store_true", help="all changed-morphology families")
    ap.add_argument("--workers", type=int, default=1, help="processes (the cores are shared)")
    args = ap.parse_args()
    from icwm.envs.tasks import resolve_tasks

    tasks = resolve_tasks(args.tasks)
    n = args.seeds if args.seeds is not None else (20 if args.morphology else 100)
    seeds = list(range(args.first_seed, args.first_seed + n))
    print(f"cores: {os.cpu_count()}  load average: {os.getloadavg()[0]:.2f}  seeds: {n}")
    configs = MORPHOLOGIES if args.morphology else (("", args.link_scale, args.spacer),)
    t0 = time.perf_counter()
    for name, link_scale, spacer in configs:
        print(f"\n== link_scale {link_scale:g}, spacer {spacer * 1000:g} mm {name and f'({name})'}")
        table(tasks, link_scale, spacer, seeds, args.workers)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
