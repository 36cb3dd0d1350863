"""AdamW with the usual decay split, and a linear-warmup + cosine-decay schedule.

Weight decay only applies to matrices that transform activations (linear / conv weights).
Norm scales, biases and embedding tables are left undecayed: decaying a LayerNorm gain or a
token embedding pulls it toward zero for no regularisation benefit (the nanoGPT / BERT
convention).
"""

from __future__ import annotations

import math

import torch
from torch import nn

# Modules whose parameters are never decayed, whatever their shape.
_NO_DECAY_MODULES = (nn.Embedding, nn.LayerNorm, nn.GroupNorm, nn.BatchNorm1d, nn.BatchNorm2d)
_NO_DECAY_MODULES += (nn.RMSNorm,) if hasattr(nn, "RMSNorm") else ()


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Two AdamW groups: ``decay`` (linear/conv weights) and ``no_decay`` (the rest).

    A parameter belongs to ``no_decay`` if it is a bias, is one-dimensional (norm gains,
    learned scalars), or lives in an embedding/norm module. Shared (tied) parameters are
    listed once; tying an embedding to a head keeps it undecayed.
    """
    no_decay_ids: set[int] = set()
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if isinstance(module, _NO_DECAY_MODULES) or name.endswith("bias") or p.ndim < 2:
                no_decay_ids.add(id(p))
    decay, no_decay, seen = [], [], set()
    for p in model.parameters():  # deduplicates tied parameters
        if not p.requires_grad or id(p) in seen:
            continue
        seen.add(id(p))
        (no_decay if id(p) in no_decay_ids else decay).append(p)
    return [
        {"params": decay, "weight_decay": weight_decay, "name": "decay"},
        {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"},
    ]


def build_optimizer(
    model: nn.Module, lr: float, weight_decay: float, betas: tuple[float, float]
) -> torch.optim.AdamW:
    return torch.optim.AdamW(param_groups(model, weight_decay), lr=lr, betas=betas)


def warmup_cosine(step: int, warmup_steps: int, total_steps: int, min_ratio: float) -> float:
    """LR multiplier at ``step``: linear 0 -> 1 over ``warmup_steps``, then cosine 1 ->
    ``min_ratio`` until ``total_steps`` (held at ``min_ratio`` after).

    The first optimiser step uses ``step=0`` and so a small non-zero rate (1/warmup), not
    zero, which would waste the step.
    """
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(
    optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, min_ratio: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    if warmup_steps < 0 or total_steps < 1:
        raise ValueError(
            f"need warmup_steps >= 0 and steps >= 1, got warmup_steps={warmup_steps}, "
            f"steps={total_steps}"
        )
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: warmup_cosine(step, warmup_steps, total_steps, min_ratio)
    )
