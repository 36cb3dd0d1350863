"""A toy ActionModel, dataset and tokenizer: the trainer's tests do not depend on the real
model or data layer, only on their interfaces (icwm.models.base, icwm.types)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from icwm.data.dataset import DatasetConfig
from icwm.models.config import ModelConfig
from icwm.train.config import TrainConfig

VOCAB = 16
MAX_LEN = 8


class ToyTokenizer:
    """Bins each action of the first dim into VOCAB ids; trailing zeros are dropped, so
    sequences are ragged (exercises the -100 padding)."""

    vocab_size = VOCAB

    def encode(self, chunk: np.ndarray) -> list[int]:
        ids = np.clip(((chunk[:, 0] + 1) / 2 * VOCAB).astype(int), 0, VOCAB - 1).tolist()
        while len(ids) > 1 and ids[-1] == 0:
            ids.pop()
        return ids[:MAX_LEN]


def save_toy_tokenizer(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "tokenizer.json").write_text(json.dumps({"kind": "toy", "vocab_size": VOCAB}))
    return path


class ToyModel(nn.Module):
    """Per-position logits from the query keypoints: an embedding, a norm, dropout (so the
    RNG state matters for exact resume) and a linear head."""

    variant = "icwm"

    def __init__(self, k: int = 4, width: int = 32, dropout: float = 0.1):
        super().__init__()
        self.pos = nn.Embedding(MAX_LEN, width)
        self.inp = nn.Linear(2 * k, width)
        self.norm = nn.LayerNorm(width)
        self.drop = nn.Dropout(dropout)
        self.head = nn.Linear(width, VOCAB)

    def loss(self, batch):
        tokens = batch["action_tokens"]  # [B, L]
        h = self.inp(batch["query_obs"].flatten(1))[:, None] + self.pos.weight[: tokens.shape[1]]
        logits = self.head(self.drop(torch.relu(self.norm(h))))  # [B, L, V]
        return F.cross_entropy(logits.flatten(0, 1), tokens.flatten(), ignore_index=-100)

    def encode_context(self, batch):
        return None

    def generate(self, batch, context_cache=None, max_new_tokens=64):
        return [[0]] * len(batch["query_obs"])


class ToyDataset(torch.utils.data.Dataset):
    """Keypoints plus numpy-global noise (the randomness a real dataset has when it draws
    context clips), action = a function of the keypoints."""

    def __init__(self, n: int = 37, k: int = 4, delay_s: float = 0.0):
        rng = np.random.default_rng(0)
        self.obs = rng.uniform(-1, 1, size=(n, k, 2)).astype(np.float32)
        self.delay_s = delay_s  # slows a run down so that a test can kill it mid-way

    def __len__(self):
        return len(self.obs)

    def __getitem__(self, i):
        if self.delay_s:
            time.sleep(self.delay_s)
        noise = np.random.normal(0, 0.05, self.obs[i].shape)  # noqa: NPY002
        obs = self.obs[i] + noise.astype(np.float32)
        actions = np.tile(np.tanh(obs.sum(0, keepdims=True))[:, :1], (5, 7)).astype(np.float32)
        return {"query_obs": obs, "actions": actions, "instruction": "reach"}


def toy_collate(samples):
    return {
        "query_obs": torch.as_tensor(np.stack([s["query_obs"] for s in samples])),
        "actions": torch.as_tensor(np.stack([s["actions"] for s in samples])),
        "instruction": [s["instruction"] for s in samples],
    }


def toy_config(tmp_path: Path, **changes) -> TrainConfig:
    tok = save_toy_tokenizer(tmp_path / "tok")
    cfg = TrainConfig(
        model=ModelConfig(),
        data=DatasetConfig(path=str(tmp_path / "data")),
        tokenizer=str(tok),
        out=str(tmp_path / "run"),
        steps=12,
        batch_size=8,
        lr=3e-3,
        warmup_steps=3,
        log_every=2,
        ckpt_every=4,
        keep_checkpoints=10,
    )
    return dataclasses.replace(cfg, **changes)


def fit_toy(cfg: TrainConfig, stop_after: int | None = None, delay_s: float = 0.0) -> ToyModel:
    """Seeded fresh toy model, trained (or resumed) by icwm.train.loop.fit."""
    from icwm.train.loop import fit

    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)  # noqa: NPY002
    model = ToyModel()
    # One thread: the toy's ops are tiny, and the shared cores make extra threads spin.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fit(
            cfg,
            model,
            ToyDataset(delay_s=delay_s),
            toy_collate,
            ToyTokenizer(),
            stop_after=stop_after,
        )
    finally:
        torch.set_num_threads(threads)
    return model
