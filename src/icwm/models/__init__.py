"""icwm.models: the ICWM sequence model, its MV/EXP baselines and the context cache.

``build_model(cfg, tokenizer)`` is the one constructor the trainer, evaluator and server
use; the backbone (the small CPU transformer or Qwen2.5-VL) is picked by ``cfg.backbone``
and configured by its own sub-config (``cfg.small``: ``SmallBackboneConfig``; ``cfg.qwen``:
``QwenConfig``). Models import nothing of icwm but ``icwm.types``: no envs, no data (what
reads the store or the simulator's cameras lives in ``icwm.train``: encoder pretraining
is ``icwm.train.pretrain``, the synthetic task ``icwm.train.synthetic``).
"""

from __future__ import annotations

from typing import Any

from icwm.models.base import ActionModel
from icwm.models.config import ModelConfig, with_instruction_vocab
from icwm.models.qwen.config import QwenConfig
from icwm.models.small_config import SmallBackboneConfig

__all__ = [
    "ActionModel",
    "ModelConfig",
    "QwenConfig",
    "SmallBackboneConfig",
    "build_model",
    "with_instruction_vocab",
]


def build_model(cfg: ModelConfig, tokenizer: Any) -> ActionModel:
    """A fresh model for ``cfg``; ``tokenizer`` is the action tokenizer (its ``vocab_size``
    sizes the action head)."""
    if cfg.backbone == "small":
        from icwm.models.small import SmallICWM

        return SmallICWM(cfg, tokenizer)
    if cfg.backbone == "qwen":
        import importlib

        qwen = importlib.import_module("icwm.models.qwen")
        return qwen.build_qwen_model(cfg, tokenizer)
    raise ValueError(f"unknown backbone {cfg.backbone!r}: valid are 'small', 'qwen'")
