"""Training throughput (samples/s) of the mv, exp and icwm variants, measured through the
real trainer (``icwm.train.run_training``: DataLoader, target tokenisation, AdamW step).

    python benchmarks/bench_train.py                         # keypoints, cpu-small preset
    python benchmarks/bench_train.py --obs-mode rgb          # 64 px images, cpu-medium
    python benchmarks/bench_train.py --dataset DIR --tokenizer TOK   # a real dataset

Without ``--dataset`` it writes a synthetic dataset (random keypoints / images, smooth
random actions) to a temp dir: throughput does not depend on what the pixels show. The
first logging window (start-up, first batches) is dropped. The figures share 2 CPU cores
with whatever else runs: noisy; compare within one run (the ratio column is vs mv).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import camera_rig
from icwm.tokenizers import FastTokenizer
from icwm.train.commands import PRESETS, run_training


def smooth_actions(rng: np.random.Generator, length: int) -> np.ndarray:
    """[L, 7] in [-1, 1]: a clipped random walk, gripper +-1 (demo-like, FAST-friendly)."""
    walk = np.clip(np.cumsum(rng.normal(0, 0.1, (length, 7)), axis=0), -1, 1)
    walk[:, 6] = np.where(np.arange(length) < length // 2, -1.0, 1.0)
    return walk.astype(np.float32)


def synthetic_dataset(root: Path, obs_mode: str, episodes: int, length: int, views: int) -> None:
    store = EpisodeStore(root, create=True)
    rig = camera_rig([30.0, 60.0, 90.0, 120.0, 240.0, 270.0, 300.0, 330.0][:views])
    for e in range(episodes):
        rng = np.random.default_rng(e)
        ep = Episode(
            episode_id=f"reach-s{e:05d}",
            states=rng.normal(size=(length, 4)),
            actions=smooth_actions(rng, length),
            proprio=rng.normal(size=(length, 8)).astype(np.float32),
            task="reach",
            instruction="reach the red target",
            success=True,
            seed=e,
        )
        store.write_episode(ep)
        for psi in rig:
            if obs_mode == "rgb":
                images = rng.integers(0, 255, (length, 64, 64, 3), dtype=np.uint8)
                store.write_view(ep.episode_id, psi.to_dict(), psi.key, images=images)
            else:
                kp = rng.uniform(-1, 1, (length, 4, 2)).astype(np.float32)
                store.write_view(ep.episode_id, psi.to_dict(), psi.key, keypoints=kp)


def fit_tokenizer(dataset: Path, out: Path, chunk: int) -> None:
    store = EpisodeStore(dataset)
    chunks = [
        a[i : i + chunk]
        for e in store.episode_ids()
        for a in [store.read_actions(e)]
        for i in range(len(a) - chunk + 1)
    ]
    FastTokenizer.fit(np.stack(chunks), vocab_size=256).save(out)


def measured_rate(run_dir: Path) -> float:
    """Mean train/samples_per_s over the logged windows, the first one dropped."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    rates = [e.value for e in events.Scalars("train/samples_per_s")]
    return float(np.mean(rates[1:] if len(rates) > 1 else rates))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--obs-mode", choices=("keypoints", "rgb"), default="keypoints")
    parser.add_argument("--variants", default="mv,exp,icwm")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    parser.add_argument("--num-workers", type=int, default=None, help="default: the preset's")
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--tokenizer", type=Path, default=None)
    args = parser.parse_args()

    preset = PRESETS["cpu-small" if args.obs_mode == "keypoints" else "cpu-medium"]
    work = Path(tempfile.mkdtemp(prefix="bench_train-"))
    dataset = args.dataset
    if dataset is None:
        dataset = work / "ds"
        t0 = time.perf_counter()
        synthetic_dataset(dataset, args.obs_mode, episodes=8, length=60, views=4)
        print(f"synthetic {args.obs_mode} dataset: {time.perf_counter() - t0:.1f} s")
    tokenizer = args.tokenizer
    if tokenizer is None:
        tokenizer = work / "tok"
        fit_tokenizer(dataset, tokenizer, preset.model.chunk)

    print(f"{'variant':<8} {'batch':>6} {'samples/s':>10} {'ratio vs mv':>12}")
    rates: dict[str, float] = {}
    for variant in args.variants.split(","):
        cfg = dataclasses.replace(
            preset,
            model=dataclasses.replace(preset.model, variant=variant),
            data=dataclasses.replace(preset.data, path=str(dataset), views="stored"),
            tokenizer=str(tokenizer),
            out=str(work / f"run-{variant}"),
            steps=args.steps,
            log_every=max(1, args.steps // 6),
            ckpt_every=args.steps,
            batch_size=args.batch_size or preset.batch_size,
            num_workers=preset.num_workers if args.num_workers is None else args.num_workers,
        )
        rates[variant] = measured_rate(run_training(cfg))
        ratio = rates[variant] / rates["mv"] if "mv" in rates else float("nan")
        print(f"{variant:<8} {cfg.batch_size:>6} {rates[variant]:>10.0f} {ratio:>12.2f}")
    print(f"(2 shared CPU cores, noisy; runs in {work})")


if __name__ == "__main__":
    main()
