"""Tabletop env throughput: control steps/s without rendering (one process) and rendered
view-frames/s at 96/128/224 px (one process and the whole machine: one worker per core).

    python benchmarks/bench_env.py [--seconds 3] [--workers N]

The baseline in the same run is raw MuJoCo physics (mj_step for one control period with
no IK, no observation), so the ratio shows what the controller and observation cost.
Other processes sharing the cores make every figure noisy: run it on an idle machine.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np

TASK = "put_red_block_on_plate"


def _timed(fn, seconds: float) -> float:
    """Calls per second of fn() over about ``seconds`` (after a warm-up call)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def control_steps_per_s(seconds: float) -> tuple[float, float]:
    import mujoco

    from icwm.envs import make_env

    env = make_env(task=TASK, obs_mode="keypoints")
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step() -> None:
        env.step(np.r_[rng.uniform(-0.3, 0.3, 6), rng.choice([-1.0, 1.0])])
        if env.steps >= 150:
            env.reset()

    env_rate = _timed(step, seconds)
    env.reset(seed=0)
    raw_rate = _timed(lambda: mujoco.mj_step(env.model, env.data, nstep=env.n_substeps), seconds)
    return env_rate, raw_rate


def _frames_worker(args: tuple[int, float, int]) -> float:
    size, seconds, n_views = args
    from icwm.envs import make_env
    from icwm.envs.psi import camera_rig

    env = make_env(task=TASK, image_size=size)
    env.reset(seed=0)
    rig = camera_rig("train")[:n_views]
    return n_views * _timed(lambda: env.render_views(rig), seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    print(f"cores: {os.cpu_count()}  load average: {os.getloadavg()[0]:.2f} (others share them)")
    env_rate, raw_rate = control_steps_per_s(args.seconds)
    print(f"control steps/s, no rendering (1 process): {env_rate:7.1f}  (target >= 300)")
    ratio = env_rate / raw_rate
    print(f"  baseline raw physics per control period: {raw_rate:7.1f}  ratio {ratio:.2f}")
    ctx = mp.get_context("spawn")  # a fresh GL context per worker
    for size in (96, 128, 224):
        one = _frames_worker((size, args.seconds, 8))
        with ctx.Pool(args.workers) as pool:
            rates = pool.map(_frames_worker, [(size, args.seconds, 8)] * args.workers)
        total = sum(rates)
        note = "  (target >= 150)" if size == 128 else ""
        print(
            f"view-frames/s at {size:3d} px: 1 process {one:7.1f}, "
            f"{args.workers} workers {total:7.1f}  (x{total / one:.2f}){note}"
        )


if __name__ == "__main__":
    main()
