"""The backbone-agnostic model interface: the small CPU backbone and Qwen2.5-VL both
implement it, so training, evaluation, probing and serving never depend on which one runs.

A batch is a dict of collated samples (keys: ``icwm.types.SAMPLE_KEYS``) plus
``action_tokens`` [B, L] long (padded with ``-100``) made by the model's action tokenizer
(``action_token_batch``; a model computes it from ``actions`` when the key is missing).
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:  # the one tokenizer contract (FAST, binning, the models' stand-ins)
    from icwm.tokenizers.protocol import ActionTokenizer


def as_tensor(x: Any, device: torch.device) -> torch.Tensor:
    """numpy arrays and tensors alike (batches may come from a collate or straight from numpy)."""
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, device=device)


def action_token_batch(tokenizer: ActionTokenizer, actions: Any) -> torch.Tensor:
    """Target chunks [B, T, 7] -> ids [B, L] long, right-padded with -100."""
    chunks = actions.detach().cpu().numpy() if isinstance(actions, torch.Tensor) else actions
    rows = [list(tokenizer.encode(np.asarray(chunk, dtype=np.float32))) for chunk in chunks]
    out = torch.full((len(rows), max(map(len, rows), default=0)), -100, dtype=torch.long)
    for i, row in enumerate(rows):
        out[i, : len(row)] = torch.tensor(row, dtype=torch.long)
    return out


class ContextSelection(Protocol):
    """What ``encode_pool`` returns: the encoded pool, from which a step takes N clips."""

    def select(self, clip_index: torch.Tensor) -> Any:
        """Clips ``clip_index`` [n] (shared by all rows) or [B, n]; the result is a
        ``context_cache`` for ``generate``."""


class ActionModel(nn.Module, abc.ABC):
    """pi(action tokens | context clips, query observation, instruction).

    What a closed-loop policy (``icwm.policy.icwm_policy.ModelPolicy``) needs from a model,
    and both backbones provide: ``cfg`` (the ModelConfig it was built from), ``variant``,
    ``omitted_ablations`` with ``set_ablation``, ``encode_pool`` and ``generate``.
    """

    variant: str  # "mv" | "exp" | "icwm"
    cfg: Any  # the icwm.models.config.ModelConfig the model was built from
    # Whether encode_context reads one shared clip pool [1, P, ...] plus context_index [B, N]
    # (icwm.train.batches.SharedContextPool).
    reads_context_pool: bool = False
    # Context ablations this model applies by leaving the input out of its sequence (set
    # with ``set_ablation``); the others are applied by zeroing the inputs. Every model
    # leaves the clips out for no_context (N = 0).
    omitted_ablations: tuple[str, ...] = ("no_context",)

    def set_ablation(self, name: str) -> None:
        """Apply context ablation ``name`` ("none" or one of ``omitted_ablations``) in every
        later ``loss`` / ``encode_context`` / ``generate``. The base model leaves nothing
        out itself (no_context is an empty context), so only "none" and "no_context" are
        accepted."""
        if name not in ("none", "no_context"):
            raise ValueError(
                f"{type(self).__name__} applies no {name!r} by omission; valid: "
                "'none', 'no_context' (zero the inputs instead)"
            )

    @torch.no_grad()
    def encode_pool(self, batch: dict[str, Any]) -> ContextSelection | None:
        """A whole probe pool (context_* [1, M, ...]) encoded once for ``select``ing N
        clips per step, or None where the model cannot cache it (every step then encodes
        its own clips). This default encodes a pool larger than ``cfg.max_context`` in
        slices and joins them, which is exact only where a clip's encoding depends on that
        clip alone (the cache type's ``concat`` says; None otherwise)."""
        m, limit = batch["context_actions"].shape[1], self.cfg.max_context
        if m <= limit:
            return self.encode_context(batch)
        if self.cfg.small.context_attention != "per_clip":
            return None
        parts = [
            self.encode_context({k: v[:, i : i + limit] for k, v in batch.items()})
            for i in range(0, m, limit)
        ]
        return type(parts[0]).concat(parts)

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
        self,
        batch: dict[str, Any],
        context_cache: Any | None = None,
        max_new_tokens: int | None = None,
        extras: dict[str, torch.Tensor] | None = None,
    ) -> list[list[int]]:
        """Greedy action-token ids per batch row, constrained to the action vocabulary,
        stopping at the end token. ``context_cache`` comes from ``encode_context`` and
        must give the same result as passing the context in ``batch``. ``extras``, when
        given, receives what the caller needs beside the ids: ``frame_azimuth`` [B]
        (radians) from a model whose actions are in its camera's yaw frame
        (``SmallBackboneConfig.action_frame``), which turns them back to the world."""
