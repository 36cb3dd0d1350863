"""FAST vs uniform binning on 7-D action chunks: tokens per chunk, reconstruction error,
encode/decode time. The tokenizers are fitted on some episodes and measured on others.

    python benchmarks/bench_tokenizer.py                       # synthetic expert-like demos
    python benchmarks/bench_tokenizer.py --dataset DIR         # an icwm dataset
    python benchmarks/bench_tokenizer.py --actions FILE.npz    # raw [L, 7] sequences
    python benchmarks/bench_tokenizer.py --tabletop-per-task 12 --quantiles 0.01 -1

Synthetic demos imitate a scripted tabletop expert: the end-effector is driven toward a
few waypoints by a saturated proportional controller (so translations ramp down
smoothly), small rotation corrections, a little actuation noise, and a binary gripper
that flips at the grasp and the release. Timings share 2 CPU cores with other work: noisy.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from icwm.tokenizers import BinningTokenizer, FastTokenizer, QuantileNormalizer, sliding_chunks
from icwm.tokenizers.commands import load_action_sequences


def synthetic_demos(n: int, seed: int) -> list[np.ndarray]:
    """n episodes of raw actions [L, 7] (L ~ 80-160), LIBERO layout, in [-1, 1]."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n):
        pos = rng.uniform(-0.2, 0.2, 3)
        steps = []
        gripper = -1.0
        for phase in range(4):  # reach, descend+grasp, carry, place+release
            target = rng.uniform(-0.25, 0.25, 3)
            for _ in range(int(rng.integers(20, 40))):
                delta = np.clip((target - pos) * 6.0, -1.0, 1.0)  # saturated P-control
                delta = delta + rng.normal(0, 0.02, 3)
                pos = pos + 0.15 * delta * 0.1
                rot = np.clip(rng.normal(0, 0.03, 3) + 0.1 * np.sin(len(steps) / 15), -1, 1)
                steps.append(np.concatenate([delta, rot, [gripper]]))
            gripper = 1.0 if phase in (0, 1) else -1.0
        episodes.append(np.clip(np.asarray(steps), -1.0, 1.0))
    return episodes


def tabletop_demos(per_task: int) -> list[np.ndarray]:
    """Scripted-expert episodes of every tabletop task (keypoint obs, nothing rendered),
    successful ones only, no-op steps dropped as in the data pipeline."""
    from icwm.data.cleaning import clean_episode
    from icwm.envs import make_env
    from icwm.envs.experts import expert_for
    from icwm.envs.tasks import TASKS

    episodes = []
    for task in TASKS:
        env = make_env("tabletop", task=task, obs_mode="keypoints")
        for ep in range(per_task):
            obs, _ = env.reset(seed=1000 + ep)
            expert, actions, done, truncated = expert_for(env), [], False, False
            while not (done or truncated):
                actions.append(np.asarray(expert.act(obs), dtype=np.float64))
                obs, _, done, truncated, _ = env.step(actions[-1])
            keep, _ = clean_episode(np.asarray(actions), bool(done))
            if keep is not None:
                episodes.append(np.asarray(actions)[keep])
        env.close()
    return episodes


def measure(tok, chunks: np.ndarray) -> dict[str, float]:
    t0 = time.perf_counter()
    ids = tok.batch_encode(chunks)
    t1 = time.perf_counter()
    decoded = tok.batch_decode(ids)
    t2 = time.perf_counter()
    t3 = time.perf_counter()
    for c in chunks[:500]:  # one chunk at a time, as a policy decodes at each replan
        tok.decode(tok.encode(c))
    single_us = 1e6 * (time.perf_counter() - t3) / min(500, len(chunks))
    lengths = np.array([len(i) for i in ids])
    err = np.abs(decoded - chunks)
    low, high = np.asarray(tok.normalizer.low), np.asarray(tok.normalizer.high)
    clipped = (chunks < low) | (chunks > high)
    return {
        "tokens mean": lengths.mean(),
        "tokens p95": np.percentile(lengths, 95),
        "tokens max": lengths.max(),
        "abs err mean": err.mean(),
        "abs err max": err.max(),
        "err max, unclipped": err[~clipped].max(),
        "clipped values %": 100 * clipped.mean(),
        "encode us/chunk": 1e6 * (t1 - t0) / len(chunks),
        "decode us/chunk": 1e6 * (t2 - t1) / len(chunks),
        "enc+dec us, 1 chunk": single_us,
        "decode failures": tok.decode_failures,  # own ids: expected 0
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path)
    parser.add_argument("--actions", type=Path)
    parser.add_argument("--episodes", type=int, default=200, help="synthetic episodes")
    parser.add_argument(
        "--tabletop-per-task", type=int, default=0, help="roll the tabletop experts instead"
    )
    parser.add_argument("--chunk", type=int, default=5)
    parser.add_argument("--vocab-size", type=int, default=1024)
    parser.add_argument("--scales", type=float, nargs="+", default=[10.0])
    parser.add_argument(
        "--quantiles",
        type=float,
        nargs="+",
        default=[0.01],
        help="0 = min/max; -1 = the fixed action range [-1, 1]",
    )
    args = parser.parse_args()

    if args.dataset or args.actions:
        sequences = load_action_sequences(args.dataset, args.actions)
        source = str(args.dataset or args.actions)
    elif args.tabletop_per_task:
        sequences = tabletop_demos(args.tabletop_per_task)
        source = f"{len(sequences)} tabletop expert episodes"
    else:
        sequences = synthetic_demos(args.episodes, seed=0)
        source = f"{args.episodes} synthetic expert-like episodes"
    # shuffled before the split so every task appears on both sides
    order = np.random.default_rng(0).permutation(len(sequences))
    sequences = [sequences[i] for i in order]
    split = max(1, int(0.8 * len(sequences)))
    if split == len(sequences):
        raise SystemExit("need at least 2 sequences to fit on some and measure on others")
    train = sliding_chunks(sequences[:split], args.chunk)
    held_out = sliding_chunks(sequences[split:], args.chunk)
    print(
        f"{source}: fit on {len(train)} chunks, measure on {len(held_out)} held-out "
        f"chunks of {held_out.shape[1:]}"
    )

    results = {}
    for q in args.quantiles:
        fixed = (-1.0, 1.0) if q < 0 else None
        normalizer = QuantileNormalizer.fit(train, max(q, 0.0), 1.0 - max(q, 0.0), fixed)
        binning = BinningTokenizer.fit(train, normalizer=normalizer)
        results[f"bin256 q={q:g}"] = measure(binning, held_out)
        for scale in args.scales:
            t1 = time.perf_counter()
            fast = FastTokenizer.fit(
                train, vocab_size=args.vocab_size, scale=scale, normalizer=normalizer
            )
            fit_s = time.perf_counter() - t1
            results[f"fast q={q:g} s={scale:g} v={fast.vocab_size}"] = measure(fast, held_out)
            print(f"  fast q={q:g} scale {scale:g}: BPE fit {fit_s:.2f} s")

    names = list(results)
    width = max(len(k) for k in results[names[0]])
    print(f"\n  {'':<{width}}  " + "  ".join(f"{n:>22}" for n in names))
    for key in results[names[0]]:
        cells = "  ".join(f"{results[n][key]:>22.4g}" for n in names)
        print(f"  {key:<{width}}  {cells}")
    for n in names:
        if n.startswith("fast"):
            base = results[f"bin256 q={n.split()[1][2:]}"]["tokens mean"]
            print(f"  {n}: tokens/chunk ratio vs binning = {results[n]['tokens mean'] / base:.3f}")


if __name__ == "__main__":
    main()
