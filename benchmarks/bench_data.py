"""Data-layer throughput: rendered view-frames/s of `icwm data render` and training
samples/s of the loader (N=5 context clips, 96 px), against training's need.

    python benchmarks/bench_data.py [--episodes 6] [--image-size 96] [--batches 20]

Training runs at ~15k tokens/s; an ICWM sample (2N+1 = 11 images at ~16 tokens each,
plus action tokens) is ~200 tokens, so the loader must deliver >= ~75 samples/s.
Figures are wall-clock on a shared machine: others' jobs on the same cores add noise.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from icwm.data.commands import CollectConfig, collect
from icwm.data.dataset import DatasetConfig, DemoDataset, collate
from icwm.data.rendering import RenderConfig, render
from icwm.data.store import EpisodeStore, dir_size

NEEDED_SAMPLES_PER_S = 75.0


def bench_render(root: str, image_size: int, workers: int, azimuths: str) -> float:
    t0 = time.perf_counter()
    frames = render(
        RenderConfig(
            path=root, azimuths=azimuths, image_size=image_size, workers=workers, modes="both"
        )
    )
    return frames / (time.perf_counter() - t0)


def bench_loader(cfg: DatasetConfig, workers: int, batches: int, batch_size: int) -> float:
    ds = DemoDataset(cfg)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(0),
    )
    it = iter(loader)
    next(it)  # worker start-up is not throughput
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        n += len(next(it)["actions"])
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=6, help="demos (put_red_block_on_plate)")
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--dir", default=None, help="work directory (default: a temp dir)")
    args = p.parse_args()
    cores = os.cpu_count() or 1
    work = args.dir or tempfile.mkdtemp(prefix="bench_data_")
    base, full = os.path.join(work, "one_worker"), os.path.join(work, "all_cores")
    for root in (base, full):
        collect(CollectConfig(out=root, tasks="put_red_block_on_plate", episodes=args.episodes))
    steps = sum(EpisodeStore(full).meta(e)["length"] for e in EpisodeStore(full).episode_ids())
    print(
        f"\n== render: {args.episodes} episodes, {steps} steps, 8 train views, "
        f"{args.image_size} px, rgb + keypoints =="
    )
    one = bench_render(base, args.image_size, 1, "train")
    allc = bench_render(full, args.image_size, cores, "train")
    print(f"render, 1 worker:        {one:8.1f} view-frames/s")
    print(
        f"render, {cores} workers:       {allc:8.1f} view-frames/s  (x{allc / one:.2f} vs 1 worker)"
    )
    print(f"dataset size on disk:    {dir_size(EpisodeStore(full).root) / 1e6:8.1f} MB")

    print(f"\n== loader: N=5 context clips, {args.image_size} px, batch {args.batch_size} ==")
    results = {}
    for in_memory in (False, True):
        cfg = DatasetConfig(path=full, views="train", n_context=5, in_memory=in_memory)
        for workers in (0, 1, 2):
            rate = bench_loader(cfg, workers, args.batches, args.batch_size)
            results[(in_memory, workers)] = rate
            print(
                f"{'in-memory' if in_memory else 'from disk'}, {workers} workers: {rate:8.1f}"
                f" samples/s  (x{rate / NEEDED_SAMPLES_PER_S:.1f} the ~75/s training needs)"
            )
    base_rate = results[(False, 0)]
    print(f"in-memory vs disk (0 workers): x{results[(True, 0)] / base_rate:.2f}")


if __name__ == "__main__":
    main()
