"""The qwen backbone through the project's training loop (accelerate, safetensors
checkpoints) and back through ``load_model``, on the tiny checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("transformers", minversion="5.0")

from icwm.data.dataset import DatasetConfig, collate  # noqa: E402
from icwm.models import build_model  # noqa: E402
from icwm.models.config import (
    ModelConfig,  # noqa: E402
    QwenConfig,
)
from icwm.models.qwen.tiny import write_tiny_checkpoint  # noqa: E402
from icwm.tokenizers.binning import BinningTokenizer  # noqa: E402
from icwm.train.checkpoint import load_model  # noqa: E402
from icwm.train.config import TrainConfig  # noqa: E402
from icwm.train.loop import fit  # noqa: E402


class TinyRgbSamples:
    """Samples in the SAMPLE_KEYS layout: 56 px images, 2 clips of 5 steps, chunk 5."""

    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng(i)

        def images(*shape):
            return torch.from_numpy(rng.integers(0, 256, (*shape, 3, 56, 56), dtype=np.uint8))

        return {
            "query_obs": images(),
            "context_start": images(2),
            "context_end": images(2),
            "context_actions": torch.from_numpy(rng.uniform(-1, 1, (2, 5, 7))).float(),
            "context_mask": torch.ones(2, dtype=torch.bool),
            "instruction": "pick up the black bowl",
            "camera": torch.tensor([30.0, 35.0]),
            "proprio": torch.zeros(8),
            "actions": torch.from_numpy(rng.uniform(-1, 1, (5, 7))).float(),
            "psi_key": "az030",
        }


@pytest.mark.slow  # three optimiser steps of the loop plus a checkpoint: ~20-60 s here
@pytest.mark.parametrize("lora_rank", [0, 4])
def test_fit_checkpoint_and_reload_the_qwen_backbone(tmp_path, lora_rank):
    checkpoint = write_tiny_checkpoint(tmp_path / "tiny-qwen")
    tokenizer = BinningTokenizer(time_horizon=5, action_dim=7, normalizer=None, n_bins=32)
    tokenizer.save(tmp_path / "tok")
    model_cfg = ModelConfig(
        variant="icwm",
        backbone="qwen",
        obs_mode="rgb",
        image_size=56,
        n_context=2,
        qwen=QwenConfig(path=str(checkpoint), lora_rank=lora_rank),
    )
    cfg = TrainConfig(
        model=model_cfg,
        data=DatasetConfig(path="unused", obs_mode="rgb"),
        tokenizer=str(tmp_path / "tok"),
        out=str(tmp_path / "run"),
        steps=3,
        batch_size=2,
        lr=1e-3,
        warmup_steps=1,
        log_every=1,
        ckpt_every=3,
    )
    torch.manual_seed(0)
    model = build_model(model_cfg, tokenizer)
    run = fit(cfg, model, TinyRgbSamples(), collate, tokenizer)
    reloaded, _, saved = load_model(run)
    assert saved.model.qwen.lora_rank == lora_rank  # saved in config.json, rebuilt from it
    assert reloaded.cfg.qwen.lora_rank == lora_rank
    batch = collate([TinyRgbSamples()[0]])
    assert reloaded.generate(batch, max_new_tokens=4) == model.eval().generate(
        batch, max_new_tokens=4
    )
