"""Psi(T): the hidden states a context induces in the small backbone, read at one layer.

Only the small backbone (``icwm.models.small.SmallICWM``) is supported: the states are read
with forward hooks on its decoder blocks, so the model code carries no analysis branch.

Poolings (which tokens stand for Psi(T)):

- ``mean``: mean over every context token of the layer's output. With ``per_clip``
  attention a context token sees its own clip only, so this is the mean of N per-clip
  encodings (what a set of clips says about psi, before the query reads it).
- ``last``: the last context token (the last clip's last token). Under ``per_clip``
  attention it summarises one clip only; under ``causal`` attention the whole context.
- ``act``: the ``<act>`` token that predicts the first action id; it attends to the whole
  context and to the query, i.e. Psi(T) as the action head receives it.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch

POOLINGS = ("mean", "last", "act")
Pooling = Literal["mean", "last", "act"]


def check_backbone(model) -> None:
    if not hasattr(model, "decoder") or not hasattr(model.decoder, "blocks"):
        raise ValueError(
            f"Psi(T) extraction needs the small backbone (decoder.blocks); got "
            f"{type(model).__name__} (backbone {getattr(model.cfg, 'backbone', '?')!r})"
        )


def _layer_index(model, layer: int) -> int:
    """0 = the tokens entering the first block, l = the output of block l; -1 = last."""
    n = len(model.decoder.blocks)
    index = n + 1 + layer if layer < 0 else layer
    if not 0 <= index <= n:
        raise ValueError(f"layer must be in [-{n + 1}, {n}] for this {n}-block model, got {layer}")
    return index


@torch.no_grad()
def context_states(
    model, batch: dict[str, Any], layer: int = -1, pooling: Pooling = "mean"
) -> np.ndarray:
    """Psi(T) [B, d] for a batch of contexts (context_* keys; ``act`` also needs query_obs
    and instruction). The model's own forward pass is run; hooks copy one layer out."""
    check_backbone(model)
    if pooling not in POOLINGS:
        raise ValueError(f"unknown pooling {pooling!r}; valid: {', '.join(POOLINGS)}")
    index = _layer_index(model, layer)
    seen: list[torch.Tensor] = []  # one entry per decoder call: [B, T, d]

    def grab(_module, args, output):
        seen.append((args[0] if index == 0 else output[0]).detach())

    target = model.decoder.blocks[max(index - 1, 0)]
    handle = (
        target.register_forward_pre_hook(lambda m, a: grab(m, a, None))
        if index == 0
        else target.register_forward_hook(grab)
    )
    try:
        if pooling == "act":
            model.generate(batch, max_new_tokens=1)
        else:
            model.encode_context(batch)
    finally:
        handle.remove()
    if not seen:
        raise RuntimeError("the hooked decoder block was never called (empty context?)")
    if pooling == "act":
        tail = seen[1] if len(seen) > 1 else seen[0]  # call 0: context prefix, 1: query
        return tail[:, -1].float().numpy()
    states = seen[0]  # [B, N * tokens_per_clip, d]
    mask = batch.get("context_mask")
    b, s = states.shape[:2]
    valid = (
        torch.ones(b, s, dtype=torch.bool)
        if mask is None
        else torch.as_tensor(mask).bool().repeat_interleave(s // torch.as_tensor(mask).shape[1], 1)
    )
    if pooling == "last":
        last = valid.long().cumsum(1).argmax(1)  # index of the last valid token
        return states[torch.arange(b), last].float().numpy()
    w = valid.float()[..., None]
    return ((states * w).sum(1) / w.sum(1).clamp(min=1)).float().numpy()
