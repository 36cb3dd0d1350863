"""Evaluation throughput (episodes per minute) of the closed-loop harness on this machine.

Baseline: the scripted expert in this process. Compared in the same run: the expert in
worker processes (all cores), the expert as Ray tasks on a local Ray with as many CPUs
(``--executor ray``; Ray's start-up is timed apart; skipped without Ray), and a small
model (ModelPolicy: 20 probes + a chunk of 5 per inference) in this process and, with
--checkpoint, in worker processes. An untrained model rarely succeeds, so its episodes
run to the step limit: per-step figures are the ones that carry over. Timings are noisy
when other jobs share the cores.

    python benchmarks/bench_eval.py [--episodes 4] [--checkpoint RUN_DIR] [--no-ray]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from icwm.eval.config import EvalConfig
from icwm.eval.harness import run_evaluation
from icwm.eval.results import ResultStore


def measure(name: str, cfg: EvalConfig, policy=None) -> dict:
    t0 = time.perf_counter()
    path = run_evaluation(cfg, show_progress=False, policy=policy)
    wall = time.perf_counter() - t0
    recs = ResultStore(path).records()
    steps = sum(r.steps for r in recs)
    row = {
        "name": name,
        "episodes": len(recs),
        "wall_s": wall,
        "eps_per_min": 60 * len(recs) / wall,
        "steps_per_s": steps / wall,
        "success": sum(r.success for r in recs) / len(recs),
        "errors": sum(r.error is not None for r in recs),
    }
    print(
        f"{name:<34} {row['episodes']:>4} ep {wall:7.1f} s {row['eps_per_min']:8.1f} ep/min "
        f"{row['steps_per_s']:7.1f} steps/s  success {100 * row['success']:5.1f}%  "
        f"errors {row['errors']}",
        flush=True,
    )
    return row


def ray_rows(base: dict, cores: int, out) -> list[dict]:
    """The expert through ``--executor ray`` on a local Ray with ``cores`` CPUs, against the
    local pool with as many workers measured just before (same load). The first Ray run
    starts Ray's worker processes (cold, like the local pool, which spawns its workers on
    every run); the second finds them warm, modules imported (as on a long-lived cluster)."""
    try:
        import ray
    except ImportError:
        print("ray: not installed (pip install -e '.[ray]'), rows skipped")
        return []
    t0 = time.perf_counter()
    ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False)
    print(f"ray start-up: {time.perf_counter() - t0:.1f} s (not counted below)", flush=True)
    try:
        cfg = EvalConfig(policy="expert", executor="ray", workers=cores, out=out("r1"), **base)
        measure(f"expert, Ray warm-up ({cores} CPUs)", cfg)  # workers import and build envs
        return [
            measure(
                f"expert, local pool {cores} workers",
                EvalConfig(policy="expert", workers=cores, out=out("e3"), **base),
            ),
            measure(
                f"expert, Ray tasks ({cores} CPUs)",
                EvalConfig(policy="expert", executor="ray", workers=cores, out=out("r2"), **base),
            ),
        ]
    finally:
        ray.shutdown()


def small_policy():
    import torch

    from icwm.models import ModelConfig, build_model
    from icwm.policy.icwm_policy import ModelPolicy
    from icwm.tokenizers.binning import BinningTokenizer

    torch.manual_seed(0)
    tok = BinningTokenizer(time_horizon=5, action_dim=7, normalizer=None, n_bins=256)
    cfg = ModelConfig(variant="icwm", obs_mode="keypoints", n_keypoints=9, max_action_tokens=35)
    model = build_model(cfg, tok).eval()
    n_params = sum(p.numel() for p in model.parameters())
    return ModelPolicy(model, tok), n_params


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4, help="per task and viewpoint")
    ap.add_argument("--suite", default="reach_red_block,push_red_block_to_purple_zone")
    ap.add_argument("--azimuths", default="30,225")
    ap.add_argument("--checkpoint", default="", help="also time this checkpoint in workers")
    ap.add_argument("--model-max-steps", type=int, default=40)
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray executor rows")
    args = ap.parse_args()
    cores = os.cpu_count()
    print(
        f"cores: {cores}; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}; "
        f"suite {args.suite}; azimuths {args.azimuths}; {args.episodes} episodes per task x view"
    )
    with tempfile.TemporaryDirectory() as tmp:
        base = dict(suite=args.suite, azimuths=args.azimuths, episodes=args.episodes)

        def out(name: str) -> str:
            return str(Path(tmp) / f"{name}.jsonl")

        import torch

        torch.set_num_threads(1)
        rows = [
            measure(
                "expert, in process", EvalConfig(policy="expert", workers=1, out=out("e1"), **base)
            )
        ]
        rows.append(
            measure(
                f"expert, {cores} workers",
                EvalConfig(policy="expert", workers=0, out=out("e2"), **base),
            )
        )
        if not args.no_ray:
            rows += ray_rows(base, cores, out)
        policy, n_params = small_policy()
        model_cfg = EvalConfig(
            checkpoint="(in-memory)",
            workers=1,
            out=out("m1"),
            max_steps=args.model_max_steps,
            **base,
        )
        rows.append(
            measure(f"small model ({n_params / 1e6:.2f}M), in process", model_cfg, policy=policy)
        )
        if args.checkpoint:
            rows.append(
                measure(
                    f"checkpoint, {cores} workers",
                    EvalConfig(
                        checkpoint=args.checkpoint,
                        workers=0,
                        out=out("m2"),
                        max_steps=args.model_max_steps,
                        **base,
                    ),
                )
            )
    print(f"load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    ref = rows[0]
    print("\nratio to the baseline (expert in process), measured in this run:")
    for r in rows[1:]:
        print(
            f"  {r['name']:<34} episodes/min x{r['eps_per_min'] / ref['eps_per_min']:.2f}  "
            f"steps/s x{r['steps_per_s'] / ref['steps_per_s']:.2f}"
        )


if __name__ == "__main__":
    main()
