"""The backbone-agnostic model interface: the small CPU backbone and Qwen2.5-VL both
implement it, so training, evaluation, probing and serving never depend on which one runs.

A batch is a dict of collated samples (keys: ``icwm.types.SAMPLE_KEYS``) plus
``action_tokens`` [B, L] long (padded with ``-100``) made by the model's action tokenizer.
"""

from __future__ import annotations

import abc
from typing import Any

import torch
from torch import nn


class ActionModel(nn.Module, abc.ABC):
    """pi(action tokens | context clips, query observation, instruction)."""

    variant: str  # "mv" | "exp" | "icwm"

    @abc.abstractmethod
    def loss(self, batch: dict[str, Any]) -> torch.Tensor:
        """Mean negative log-likelihood of the action tokens only (scalar)."""

    @abc.abstractmethod
    def encode_context(self, batch: dict[str, Any]) -> Any:
        """Everything that depends only on the context clips (per-clip encodings and, where
        the backbone allows, the key/value prefix), reusable while the context is fixed."""

    @abc.abstractmethod
    @torch.no_grad()
    def generate(
        self, batch: dict[str, Any], context_cache: Any | None = None, max_new_tokens: int = 64
    ) -> list[list[int]]:
        """Greedy action-token ids per batch row, constrained to the action vocabulary,
        stopping at the end token. ``context_cache`` comes from ``encode_context`` and
        must give the same result as passing the context in ``batch``."""
