"""Load benchmark for ``icwm serve`` on loopback: requests/s and p50/p99 latency of ``infer``
with 1, 4 and 16 concurrent sessions (robots), each holding its own 20-clip probe pool,
without and with cross-session batching (``--max-batch 1`` vs ``--max-batch 16``).

The server runs as a separate process (the real ``icwm serve`` command) so that the clients'
Python threads do not share its interpreter lock; clients are threads here. Baselines
measured in the same run: the policy called in-process (no network), and 1 session without
batching. Goal (issue 20): 16 sessions >= 4x the 1-session throughput at p99 <= 2x.

    python benchmarks/bench_serve.py                       # a tiny checkpoint trained now
    python benchmarks/bench_serve.py --checkpoint runs/x   # a trained checkpoint
    python benchmarks/bench_serve.py --policy echo --delay-ms 20   # the echo test policy
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from icwm.client import PolicyClient

WARMUP_CALLS = 3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_checkpoint(out: Path) -> str:
    """The tests' tiny icwm keypoints checkpoint (4 training steps; a few seconds)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # a script: no pytest
    from support.serve_testkit import train_tiny_checkpoint

    return str(train_tiny_checkpoint(out))


def start_server(args: argparse.Namespace, port: int, max_batch: int) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "icwm",
        "serve",
        "--port",
        str(port),
        "--log-level",
        "WARNING",
        "--workers",
        str(args.workers),
        "--max-batch",
        str(max_batch),
        "--max-connections",
        str(max(32, max(args.levels) + 2)),
    ]
    if args.policy == "checkpoint":
        cmd += ["--checkpoint", args.checkpoint]
    else:
        cmd += [
            "--policy",
            "echo",
            "--echo-obs-shape",
            *map(str, args.obs_shape),
            "--echo-delay-ms",
            str(args.delay_ms),
        ]
    proc = subprocess.Popen(cmd)
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    deadline = time.time() + 300
    while True:
        try:
            opener.open(f"http://127.0.0.1:{port}/healthz", timeout=2).close()
            return proc
        except OSError:
            if proc.poll() is not None or time.time() > deadline:
                raise SystemExit("the server did not start") from None
            time.sleep(0.2)


def random_obs(meta: dict, rng: np.random.Generator) -> np.ndarray:
    shape = meta["obs_shape"]
    if meta["obs_dtype"] == "uint8":
        return rng.integers(0, 256, shape, dtype=np.uint8)
    return rng.uniform(-1, 1, shape).astype(np.float32)


def fake_pool(meta: dict, rng: np.random.Generator, m: int = 20):
    k = meta.get("clip_steps") or 4
    start = np.stack([random_obs(meta, rng) for _ in range(m)])
    end = np.stack([random_obs(meta, rng) for _ in range(m)])
    return start, rng.uniform(-1, 1, (m, k, 7)).astype(np.float32), end


def run_level(url: str, sessions: int, seconds: float) -> dict[str, float]:
    latencies: list[list[float]] = [[] for _ in range(sessions)]
    queue_ms: list[list[float]] = [[] for _ in range(sessions)]
    batch: list[list[float]] = [[] for _ in range(sessions)]
    clients = [PolicyClient(url) for _ in range(sessions)]
    for i, c in enumerate(clients):
        c.send_pool(*fake_pool(c.metadata, np.random.default_rng(i)))
    barrier = threading.Barrier(sessions + 1)
    stop = threading.Event()

    def robot(i: int) -> None:
        c = clients[i]
        obs = {c.metadata["obs_key"]: random_obs(c.metadata, np.random.default_rng(100 + i))}
        for _ in range(WARMUP_CALLS):  # first calls pay for lazy init, not steady state
            c.infer(obs, "put the red block on the plate")
        barrier.wait()
        while not stop.is_set():
            t0 = time.perf_counter()
            c.infer(obs, "put the red block on the plate")
            latencies[i].append((time.perf_counter() - t0) * 1e3)
            queue_ms[i].append(c.last_timing.get("queue_ms", float("nan")))
            batch[i].append(c.last_timing.get("batch", 1))

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(sessions)]
    for t in threads:
        t.start()
    barrier.wait()
    t_start = time.perf_counter()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t_start
    for c in clients:
        c.close()
    lat = np.concatenate([np.array(x) for x in latencies])
    queue = np.concatenate([np.array(x) for x in queue_ms])
    return {
        "sessions": sessions,
        "requests": len(lat),
        "rps": len(lat) / elapsed,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "queue_p50_ms": float(np.nanpercentile(queue, 50)),
        "batch_mean": float(np.mean(np.concatenate([np.array(x) for x in batch]))),
    }


def in_process_baseline(args: argparse.Namespace, meta: dict, seconds: float) -> float:
    """ms per predict_action with the policy in this process (no server, no network)."""
    if args.policy == "checkpoint":
        from icwm.policy.loading import load_policy

        policy = load_policy(args.checkpoint)
    else:
        from icwm.serve.echo_policy import ContextEchoPolicy

        policy = ContextEchoPolicy(obs_shape=tuple(args.obs_shape), delay_ms=args.delay_ms)
    from icwm.types import ClipPool

    rng = np.random.default_rng(0)
    policy.set_context(ClipPool(*fake_pool(meta, rng), psi={}))
    obs = {meta["obs_key"]: random_obs(meta, rng)}
    for _ in range(WARMUP_CALLS):
        policy.predict_action(obs, "put the red block on the plate")
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        policy.predict_action(obs, "put the red block on the plate")
        n += 1
    return (time.perf_counter() - t0) * 1e3 / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", default=None, help="a training run dir (default: a tiny one)")
    p.add_argument("--policy", choices=["checkpoint", "echo"], default="checkpoint")
    p.add_argument("--sessions", default="1,4,16", help="comma list of concurrent sessions")
    p.add_argument("--seconds", type=float, default=4.0, help="duration of each level")
    p.add_argument("--delay-ms", type=float, default=0.0, help="echo policy's simulated compute")
    p.add_argument("--obs-shape", type=int, nargs="+", default=[64, 64, 3])
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--max-batch", type=int, default=16, help="the batched server's max batch")
    args = p.parse_args()
    args.levels = [int(s) for s in args.sessions.split(",")]
    with tempfile.TemporaryDirectory(prefix="bench-serve-") as tmp:
        if args.policy == "checkpoint" and not args.checkpoint:
            args.checkpoint = tiny_checkpoint(Path(tmp))
        run(args)
    print(f"load average during the run: {os.getloadavg()[0]:.2f} (1 min), cpus {os.cpu_count()}")


def run(args: argparse.Namespace) -> None:
    results: dict[tuple[str, int], dict[str, float]] = {}
    base_ms = None
    for mode, max_batch in (("unbatched", 1), ("batched", args.max_batch)):
        port = free_port()
        proc = start_server(args, port, max_batch)
        try:
            url = f"ws://127.0.0.1:{port}"
            meta = PolicyClient(url).metadata
            if base_ms is None:
                base_ms = in_process_baseline(args, meta, min(args.seconds, 2.0))
                print(
                    f"policy: {meta.get('model') or meta['variant']}, obs {meta['obs_shape']} "
                    f"{meta['obs_dtype']}, chunk {meta['chunk_size']}; in-process "
                    f"predict_action {base_ms:.3f} ms ({1e3 / base_ms:.0f}/s)"
                )
                print(
                    f"{'mode':>10} {'sessions':>8} {'requests':>9} {'req/s':>9} {'p50 ms':>8} "
                    f"{'p99 ms':>8} {'queue p50':>10} {'batch':>6} {'req/s vs 1':>10} "
                    f"{'p99 vs 1':>9}"
                )
            for n in args.levels:
                r = results[mode, n] = run_level(url, n, args.seconds)
                one = results["unbatched", args.levels[0]]  # the baseline: 1 session, unbatched
                print(
                    f"{mode:>10} {n:>8} {r['requests']:>9} {r['rps']:>9.1f} {r['p50_ms']:>8.2f} "
                    f"{r['p99_ms']:>8.2f} {r['queue_p50_ms']:>10.2f} {r['batch_mean']:>6.2f} "
                    f"{r['rps'] / one['rps']:>9.2f}x {r['p99_ms'] / one['p99_ms']:>8.2f}x",
                    flush=True,
                )
        finally:
            proc.terminate()
            proc.wait(timeout=10)
    top, one = max(args.levels), results["unbatched", args.levels[0]]
    for mode in ("unbatched", "batched"):
        r = results[mode, top]
        x, lat = r["rps"] / one["rps"], r["p99_ms"] / one["p99_ms"]
        met = "met" if x >= 4 and lat <= 2 else "not met"
        print(
            f"{mode}: {top} sessions give {x:.2f}x the 1-session throughput at p99 {lat:.2f}x "
            f"(goal >= 4x at <= 2x: {met})"
        )


if __name__ == "__main__":
    main()
