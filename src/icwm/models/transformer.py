"""A plain pre-norm causal transformer (nanoGPT style) whose layers take a key/value past.

Attention is computed as ``softmax(q k^T / sqrt(hd) + mask) v`` over ``[past, current]``
keys, so a context prefix can be run once, its per-layer keys/values kept, and the query
part run later against them: the result is the same as one pass over the whole sequence.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

KV = tuple[torch.Tensor, torch.Tensor]  # keys, values: [B, H, S, hd] each


class SelfAttention(nn.Module):
    def __init__(self, d_model: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head = n_head
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, past: KV | None
    ) -> tuple[torch.Tensor, KV]:
        """x [B, T, d]; allowed [B, T, P+T] bool (True = may attend); past keys [B, H, P, hd].

        Returns the output [B, T, d] and this call's own keys/values [B, H, T, hd].
        """
        b, t, d = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.n_head, d // self.n_head).permute(2, 0, 3, 1, 4)
        keys, values = (
            (k, v) if past is None else (torch.cat([past[0], k], 2), torch.cat([past[1], v], 2))
        )
        y = F.scaled_dot_product_attention(
            q,
            keys,
            values,
            attn_mask=allowed[:, None],
            dropout_p=self.dropout if self.training else 0.0,
        )
        return self.proj(y.transpose(1, 2).reshape(b, t, d)), (k, v)


class Block(nn.Module):
    def __init__(self, d_model: int, n_head: int, dropout: float):
        super().__init__()
        self.ln1 = nn.LayerNorm(d_model)
        self.attn = SelfAttention(d_model, n_head, dropout)
        self.ln2 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, 4 * d_model),
            nn.GELU(),
            nn.Linear(4 * d_model, d_model),
            nn.Dropout(dropout),
        )

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, past: KV | None
    ) -> tuple[torch.Tensor, KV]:
        y, kv = self.attn(self.ln1(x), allowed, past)
        x = x + y
        return x + self.mlp(self.ln2(x)), kv


class Decoder(nn.Module):
    """A stack of blocks; ``forward`` takes one past per layer and returns the new ones."""

    def __init__(self, d_model: int, n_layer: int, n_head: int, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(Block(d_model, n_head, dropout) for _ in range(n_layer))
        self.ln_f = nn.LayerNorm(d_model)

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, past: list[KV] | None = None
    ) -> tuple[torch.Tensor, list[KV]]:
        """x [B, T, d], allowed [B, T, P+T] -> normed output [B, T, d], per-layer (k, v)."""
        new: list[KV] = []
        for i, block in enumerate(self.blocks):
            x, kv = block(x, allowed, None if past is None else past[i])
            new.append(kv)
        return self.ln_f(x), new


def concat_kv(a: list[KV], b: list[KV]) -> list[KV]:
    """Per-layer concatenation along the sequence axis."""
    return [
        (torch.cat([ka, kb], 2), torch.cat([va, vb], 2))
        for (ka, va), (kb, vb) in zip(a, b, strict=True)
    ]
