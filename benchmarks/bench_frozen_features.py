"""Per-sample cost of adding frozen-encoder features to a training sample: looked up by
frame index (``FeaturedDataset``, the training path) against by a checksum of each
image's bytes (the ``FrozenFeatures`` transform on a bare sample), both measured in this
run on the same synthetic in-RAM dataset (64 px RGB, N=5 context clips: 11 images per
sample), with the bare sample's cost as the baseline.

python benchmarks/bench_frozen_features.py [--samples 400] [--image-size 64] [--source probes]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def make_store(root: Path, size: int, views: int, episodes: int, length: int, probes: int):
    from icwm.data.store import Episode, EpisodeStore
    from icwm.envs.psi import camera_rig
    from icwm.types import ClipPool

    store = EpisodeStore(root, create=True)
    rng = np.random.default_rng(0)
    rig = camera_rig(tuple(30.0 * (v + 1) for v in range(views)))
    for e in range(episodes):
        ep = Episode(
            episode_id=f"reach-s{e:05d}", states=rng.normal(size=(length, 4)),
            actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            proprio=rng.normal(size=(length, 8)).astype(np.float32), task="reach",
            instruction="reach", success=True, seed=e,
        )  # fmt: skip
        store.write_episode(ep)
        for psi in rig:
            imgs = rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8)
            store.write_view(ep.episode_id, psi.to_dict(), psi.key, images=imgs)
    for psi in rig:
        frames = rng.integers(0, 256, (probes + 1, size, size, 3), dtype=np.uint8)
        actions = rng.uniform(-1, 1, (probes, 5, 7)).astype(np.float32)
        pool = ClipPool(frames[:-1], actions, frames[1:], psi.to_dict())
        store.write_probes("random", psi.key, {"rgb": pool})
    return store


def per_sample_ms(get, n: int, repeats: int) -> float:
    """The best of ``repeats`` passes over samples 0..n-1, in ms per sample."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            get(i)
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=400)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--source", choices=("segments", "probes"), default="probes")
    args = p.parse_args()

    from icwm.data.dataset import DatasetConfig, DemoDataset, TransformedDataset
    from icwm.train.features import FeatureCache, FeaturedDataset, FrozenFeatures

    with tempfile.TemporaryDirectory(prefix="bench-frozen-") as tmp:
        store = make_store(Path(tmp) / "ds", args.image_size, 4, 8, 40, 200)
        cfg = DatasetConfig(
            path=str(store.root), views="stored", n_context=5, context_source=args.source,
            in_memory=True,
        )  # fmt: skip
        ds = DemoDataset(cfg)

        def encode(frames: np.ndarray) -> np.ndarray:  # [L, H, W, 3] -> [L, 3]: cheap
            return frames.mean(axis=(1, 2), dtype=np.float32)

        features = FrozenFeatures.compute(ds, encode, ("bench",), FeatureCache("bench", 1))
        n = min(args.samples, len(ds))
        order = np.random.default_rng(0).permutation(len(ds))[:n]
        hashed, indexed = TransformedDataset(ds, features), FeaturedDataset(ds, features)
        base = per_sample_ms(lambda i: ds[int(order[i])], n, args.repeats)
        by_hash = per_sample_ms(lambda i: hashed[int(order[i])], n, args.repeats)
        by_index = per_sample_ms(lambda i: indexed[int(order[i])], n, args.repeats)
        # the transform alone, on samples (and their frame indices) drawn beforehand
        pairs = [ds.sample_frames(int(i)) for i in order]
        hash_only = per_sample_ms(lambda i: features(pairs[i][0]), n, args.repeats)
        index_only = per_sample_ms(lambda i: features.indexed(*pairs[i]), n, args.repeats)
    print(f"{n} samples, {args.image_size} px, N=5 ({args.source}), best of {args.repeats}")
    print(f"sample alone:              {base:.3f} ms/sample")
    print(f"+ features by checksum:    {by_hash:.3f} ms/sample (+{by_hash - base:.3f})")
    print(f"+ features by frame index: {by_index:.3f} ms/sample (+{by_index - base:.3f})")
    print(f"transform alone: checksum {hash_only:.3f} ms/sample, index {index_only:.3f}")
    print(f"ratio checksum / index: {by_hash / by_index:.2f}x per sample (loading included), "
          f"{hash_only / index_only:.1f}x for the transform alone")  # fmt: skip


if __name__ == "__main__":
    main()
