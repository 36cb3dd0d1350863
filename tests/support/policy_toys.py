"""Tiny real models and checkpoints for the policy tests (tests/support, on pytest's pythonpath)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from icwm.models import ModelConfig, build_model
from icwm.tokenizers.binning import BinningTokenizer

N_KEYPOINTS = 9  # the tabletop env: the end-effector + 8 scene objects


def tiny_cfg(**kw) -> ModelConfig:
    base = dict(
        variant="icwm", obs_mode="keypoints", n_keypoints=N_KEYPOINTS, n_context=3,
        clip_steps=5, chunk=5, d_model=32, n_layer=1, n_head=2, keypoint_hidden=32,
        max_action_tokens=40, max_instruction_words=12,
    )  # fmt: skip
    base.update(kw)
    return ModelConfig(**base)


def tokenizer() -> BinningTokenizer:
    return BinningTokenizer(time_horizon=5, action_dim=7, normalizer=None, n_bins=32)


def tiny_model(seed: int = 0, **kw):
    torch.manual_seed(seed)
    return build_model(tiny_cfg(**kw), tokenizer()).eval()


class _Accel:
    is_main_process, process_index = True, 0

    def wait_for_everyone(self) -> None:
        pass


def write_checkpoint(run_dir: Path, seed: int = 0, **kw) -> Path:
    """A run directory with one checkpoint of a tiny untrained model (the trainer's own
    save_checkpoint, so load_policy is tested against the real on-disk layout)."""
    from icwm.data.dataset import DatasetConfig
    from icwm.train.checkpoint import save_checkpoint
    from icwm.train.config import TrainConfig, config_to_dict

    model = tiny_model(seed, **kw)
    tok_dir = tokenizer().save(run_dir / "tok")
    cfg = TrainConfig(model=model.cfg, data=DatasetConfig(path="unused"), tokenizer=str(tok_dir),
                      out=str(run_dir))  # fmt: skip
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    save_checkpoint(
        run_dir / "checkpoints", 1, accelerator=_Accel(), model=model, optimizer=opt,
        scheduler=sched, trainer_state={"step": 1}, config_json=json.dumps(config_to_dict(cfg)),
        tokenizer_dir=tok_dir, keep=1,
    )  # fmt: skip
    return run_dir


def keypoint_obs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"keypoints": rng.uniform(-1, 1, (N_KEYPOINTS, 2)).astype(np.float32),
            "proprio": np.zeros(8, np.float32)}  # fmt: skip
