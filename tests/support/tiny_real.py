"""A tiny on-disk dataset (keypoints, two training azimuths), a fitted binning tokenizer
and a small-model TrainConfig: the real data layer, tokenizer and model end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from icwm.data.dataset import DatasetConfig
from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import camera_rig
from icwm.models.config import ModelConfig, SmallBackboneConfig
from icwm.tokenizers import BinningTokenizer
from icwm.train.config import TrainConfig

AZIMUTHS = (30.0, 60.0)
K = 3


def make_dataset(root: Path, episodes: int = 3, length: int = 14) -> Path:
    store = EpisodeStore(root, create=True)
    for e in range(episodes):
        rng = np.random.default_rng(e)
        ep = Episode(
            episode_id=f"reach-s{e:05d}",
            states=rng.normal(size=(length, 4)),
            actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            proprio=rng.normal(size=(length, 8)).astype(np.float32),
            task="reach",
            instruction="reach the red target",
            success=True,
            seed=e,
        )
        store.write_episode(ep)
        for psi in camera_rig(AZIMUTHS):
            kp = rng.uniform(-1, 1, (length, K, 2)).astype(np.float32)
            store.write_view(ep.episode_id, psi.to_dict(), psi.key, keypoints=kp)
    return root


def make_tokenizer(path: Path, chunk: int = 5) -> Path:
    chunks = np.random.default_rng(0).uniform(-1, 1, (64, chunk, 7))
    BinningTokenizer.fit(chunks, n_bins=16).save(path)
    return path


def tiny_config(tmp_path: Path, variant: str = "icwm", **changes) -> TrainConfig:
    data = tmp_path / "ds"
    if not data.exists():
        make_dataset(data)
    tok = tmp_path / "tok"
    if not tok.exists():
        make_tokenizer(tok)
    model = ModelConfig(
        variant=variant,
        obs_mode="keypoints",
        n_keypoints=K,
        n_context=2,
        small=SmallBackboneConfig(d_model=32, n_layer=1, n_head=2, keypoint_hidden=32, dropout=0.1),
    )
    cfg = TrainConfig(
        model=model,
        data=DatasetConfig(path=str(data), views="stored", obs_mode="keypoints"),
        tokenizer=str(tok),
        out=str(tmp_path / f"run-{variant}"),
        steps=6,
        batch_size=4,
        lr=1e-3,
        warmup_steps=2,
        log_every=2,
        ckpt_every=3,
    )
    import dataclasses

    return dataclasses.replace(cfg, **changes)
