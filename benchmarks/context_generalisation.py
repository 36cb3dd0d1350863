"""Does an ICWM model read the geometry of its clips, or recognise the clips it trained on?

A model trained on probe pools can lower its loss by memorising which pool a clip comes
from instead of reading how the action moved the image. This records *fresh* probe pools
for the training views (other scenes: another seed) and prints the action-token NLL of the
training samples with N clips from (a) the training pool, (b) the fresh pool and (c) the
false-context pool (psi + 180 degrees, or the nearest stored azimuth). A model that reads
the geometry scores (a) ~ (b) < MV's NLL < (c); a memorising one (a) < MV <= (b).

Measured 2026-12-13 on the keypoints preset's data (icwm, 700 x 256, bilinear clips):
400 training probes per view from 20 scenes: (a) 0.83, (b) 1.40, (c) 2.77, MV 1.20 --
memorised; 2000 from 400 scenes: (a) 1.01, (b) 1.02, (c) 2.11.

    python benchmarks/context_generalisation.py --run runs/keypoints/checkpoints/icwm \
        --dataset runs/keypoints/dataset
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from icwm.data.dataset import DatasetConfig, DemoDataset, collate
from icwm.data.rendering import (
    ProbeConfig,
    probe_env_meta,
    probe_scene_list,
    probe_scenes,
    write_probe_pools,
)
from icwm.data.store import EpisodeStore
from icwm.envs.psi import SystemConfig
from icwm.train.batches import ActionTokenCollate
from icwm.train.checkpoint import load_model


def record_fresh_pools(path: str, views: list[SystemConfig], cfg: ProbeConfig, name: str) -> None:
    """Probe pools of other scenes (cfg.seed) for ``views``, stored as strategy ``name``."""
    store = EpisodeStore(path)
    env_meta = probe_env_meta(store)
    scenes = probe_scene_list(cfg.n_probes, cfg.probes_per_scene)
    views_out, actions = probe_scenes([v.to_dict() for v in views], cfg, env_meta, scenes)
    write_probe_pools(store, name, views, views_out, actions, task=env_meta["task"], seed=cfg.seed)


def mean_nll(model, tokenizer, cfg: DatasetConfig, n: int, seed: int) -> float:
    ds = DemoDataset(cfg)
    to_batch = ActionTokenCollate(collate, tokenizer)
    idx = np.random.default_rng(seed).choice(len(ds), min(n, len(ds)), replace=False)
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(idx), 256):
            rows = idx[i : i + 256]
            total += float(model.loss(to_batch([ds[int(j)] for j in rows]))) * len(rows)
    return total / len(idx)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="icwm training run (trained on probes)")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--probes", type=int, default=400, help="fresh clips per view")
    ap.add_argument("--per-scene", type=int, default=5)
    ap.add_argument("--seed", type=int, default=5000, help="first scene of the fresh pools")
    ap.add_argument("--samples", type=int, default=2048)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, tokenizer, _ = load_model(args.run)
    model.eval()
    m = model.cfg
    base = DatasetConfig(
        path=args.dataset, views="train", obs_mode=m.obs_mode, n_context=m.n_context,
        clip_steps=m.clip_steps, chunk=m.chunk, context_source="probes", seed=123,
    )  # fmt: skip
    fresh = f"random-seed{args.seed}"
    store = EpisodeStore(args.dataset)
    views = [v for v in DemoDataset(base).psis.values() if v.key in store.probe_keys("random")]
    if not set(store.probe_keys(fresh)) >= {v.key for v in views}:
        record_fresh_pools(args.dataset, views, ProbeConfig(
            path=args.dataset, n_probes=args.probes, probes_per_scene=args.per_scene,
            seed=args.seed, image_size=m.image_size, modes=m.obs_mode, clip_steps=m.clip_steps,
        ), fresh)  # fmt: skip
    rows = {
        "training pool": base,
        "fresh pool": DatasetConfig(**{**base.__dict__, "probe_strategy": fresh}),
        "false context": DatasetConfig(**{**base.__dict__, "false_context": True}),
    }
    print(f"action-token NLL of {args.samples} training samples, N={m.n_context} clips from:")
    for name, cfg in rows.items():
        print(f"  {name:<14} {mean_nll(model, tokenizer, cfg, args.samples, 0):.3f}")


if __name__ == "__main__":
    main()
