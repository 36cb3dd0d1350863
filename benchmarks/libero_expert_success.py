"""Scripted LIBERO experts: success per task over the suite's fixed initial states
(issue 8: target 90 % or more per task).

    python benchmarks/libero_expert_success.py [--tasks libero_spatial] [--inits 0-4]

``--tasks``: a suite (``libero_spatial``, ``libero_object``), a task id or a comma list;
``--inits``: init-state indices (``0-4``, ``0,7,9``; the suites have 50 per task). One
process, no rendering (the experts read privileged state only): ~0.3 s per control step
on a shared CPU core, so an episode costs 30-70 s. Prints one row per task: success %,
mean control steps of the successful episodes and the init states that failed (replay
them with ``run_expert_episode(env, init)`` from ``icwm.data.libero``).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def parse_inits(spec: str) -> list[int]:
    out: list[int] = []
    for tok in (t.strip() for t in spec.split(",")):
        if "-" in tok:
            a, b = (int(x) for x in tok.split("-"))
            out.extend(range(a, b + 1))
        elif tok:
            out.append(int(tok))
    return out


def run_task(task: str, inits: list[int]) -> tuple[list[bool], list[int]]:
    from icwm.data.libero import run_expert_episode
    from icwm.envs.libero.env import LiberoConfig, LiberoEnv

    env = LiberoEnv(LiberoConfig(task=task, obs_mode="state"))
    wins, steps = [], []
    for k in inits:
        demo = run_expert_episode(env, k)
        wins.append(demo["success"])
        steps.append(len(demo["actions"]))
    env.close()
    return wins, steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tasks", default="libero_spatial", help="suite, task or comma list")
    ap.add_argument("--inits", default="0-4", help="init-state indices, e.g. 0-4 or 0,7,9")
    args = ap.parse_args()
    from icwm.envs.libero.suites import resolve_tasks

    tasks = resolve_tasks(args.tasks)
    inits = parse_inits(args.inits)
    print(f"cores: {os.cpu_count()}  load average: {os.getloadavg()[0]:.2f}  inits: {inits}")
    print(f"{'task':20s} {'success %':>9s} {'mean steps':>10s}  failed inits", flush=True)
    t0 = time.perf_counter()
    total, rows = [], []
    for task in tasks:
        wins, steps = run_task(task, inits)
        rate = 100.0 * float(np.mean(wins))
        ok = [s for s, w in zip(steps, wins, strict=True) if w]
        mean = float(np.mean(ok)) if ok else float("nan")
        failed = [k for k, w in zip(inits, wins, strict=True) if not w]
        print(f"{task:20s} {rate:9.1f} {mean:10.1f}  {failed if failed else ''}", flush=True)
        total.extend(wins)
        rows.append((task, rate))
    worst = min(rows, key=lambda r: r[1])
    print(f"overall {100.0 * np.mean(total):.1f} %  lowest: {worst[0]} {worst[1]:.1f} %")
    print(f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
