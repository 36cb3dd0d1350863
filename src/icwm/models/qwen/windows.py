"""Parallel clip windows (``QwenConfig.clip_windows="parallel"``): a context cache that
survives resampling the clips at every step.

Layout of one row (P preamble tokens, N clips, then the query):

    preamble (system prompt, "Interaction clips of this setup:")  positions 0 .. P-1
    clip k: every clip starts at position P; sees the preamble and itself (causal)
    query ("Current view: <image> Task: ..." and the answer): starts after the largest
          clip position; sees everything before it (causal)

No clip sees another, and a clip's ids do not depend on its slot (the prompt builder
tokenizes each clip on its own, unnumbered), so a clip's key/values are the same in every
selection: ``ParallelPool`` computes the preamble once per row and each pool clip once
(against the preamble), and a selection of N clips is their concatenation. Training and the
uncached path run the whole sequence with the same positions and ``window_mask``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from transformers.cache_utils import DynamicCache

from icwm.models.qwen.sequence import EncodedPrompt, batch_rows

if TYPE_CHECKING:
    from icwm.models.qwen.model import PrefixCache, QwenActionModel

PAD_SEGMENT = -1


def segments(enc: EncodedPrompt) -> torch.Tensor:
    """[L] long: 0 for the preamble, k for clip k (1-based), N + 1 for the query."""
    seg = torch.zeros(len(enc.ids), dtype=torch.long)
    spans = enc.clip_spans or []
    for k, (start, end) in enumerate(spans, start=1):
        seg[start:end] = k
    seg[enc.prefix_len :] = len(spans) + 1
    return seg


def window_mask(seg: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """[B, L] segment ids (PAD_SEGMENT for padding; the query's is each row's maximum) ->
    [B, 1, L, L] additive mask (0: may attend, dtype's min: may not).

    Token i sees token j <= i when j is in the preamble, in i's own segment, or i is in the
    query. Padding sees only itself (no fully masked rows, so no NaN)."""
    length = seg.shape[1]
    causal = torch.ones(length, length, dtype=torch.bool, device=seg.device).tril()
    query = seg.max(dim=1, keepdim=True).values  # [B, 1]
    qi, kj = seg[:, :, None], seg[:, None, :]  # [B, L, 1], [B, 1, L]
    allowed = ((kj == 0) | (kj == qi) | (qi == query[:, :, None])) & (kj != PAD_SEGMENT)
    allowed &= causal
    eye = torch.eye(length, dtype=torch.bool, device=seg.device)
    allowed |= eye & (qi == PAD_SEGMENT)
    zero = torch.zeros((), dtype=dtype, device=seg.device)
    return torch.where(allowed, zero, torch.finfo(dtype).min)[:, None]


def window_positions(
    model: QwenActionModel, ids: torch.Tensor, grid: torch.Tensor | None, enc: EncodedPrompt
) -> torch.Tensor:
    """[L] ids of one row (``enc``), ``grid`` [M, 3] of its images -> [3, L] positions."""
    spans = enc.clip_spans or []
    first = spans[0][0] if spans else enc.prefix_len
    parts = [(0, first), *spans, (enc.prefix_len, len(ids))]  # preamble, clips, query
    pieces, used, clip_offset, top = [], 0, 0, 0
    for k, (start, end) in enumerate(parts):
        part = ids[start:end]
        n_img = int((part == model.builder.vision_start_id).sum())
        sub = grid[used : used + n_img] if n_img else None
        used += n_img
        offset = 0 if k == 0 else clip_offset if k <= len(spans) else top
        if len(part):
            pos = model._positions(part[None], sub, None)[:, 0] + offset  # [3, end - start]
            top = max(top, int(pos.max()) + 1)
        else:
            pos = torch.zeros(3, 0, dtype=torch.long, device=ids.device)
        pieces.append(pos)
        if k == 0:
            clip_offset = top
    return torch.cat(pieces, dim=1)


def window_inputs(
    model: QwenActionModel, encoded: list[EncodedPrompt], ids: torch.Tensor, grid: Any
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Right-padded ``ids`` [B, L] of ``encoded`` (or the first L of one) -> (positions
    [3, B, L], the mask mapping the decoder layers take)."""
    b, length = ids.shape
    positions = torch.zeros(3, b, length, dtype=torch.long, device=ids.device)
    seg = torch.full((b, length), PAD_SEGMENT, dtype=torch.long)
    used = 0
    for r, enc in enumerate(encoded):
        n = min(len(enc.ids), length)  # a prompt may be run up to a point (teacher forcing)
        n_img = int((ids[r, :n] == model.builder.vision_start_id).sum())
        sub = grid[used : used + n_img] if n_img else None
        used += n_img
        positions[:, r, :n] = window_positions(model, ids[r, :n], sub, enc)
        seg[r, :n] = segments(enc)[:n]
    dtype = model.backbone.get_input_embeddings().weight.dtype
    mask = window_mask(seg.to(ids.device), dtype)
    return positions, {"full_attention": mask, "sliding_attention": mask}


def _kv(cache: Any, start: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each layer's (keys, values) [1, heads, T - start, d] from token ``start`` on."""
    return [(layer.keys[:, :, start:], layer.values[:, :, start:]) for layer in cache.layers]


class ParallelPool:
    """The preamble and every pool clip of B rows, each computed once per ablation."""

    def __init__(self, model: QwenActionModel, batch: dict[str, Any]) -> None:
        self.model, self.batch = model, batch
        self._preambles: dict[tuple[str, int], tuple[list[int], list, int]] = {}
        self._clips: dict[tuple[str, int, int], tuple[list[int], list, int]] = {}

    @torch.no_grad()
    def _clip(self, row: int, clip: int) -> tuple[list[int], list, int]:
        """(ids, per-layer key/values, next position after it) of one clip of one row."""
        ablation = self.model.ablation
        key = (ablation, row, clip)
        if key in self._clips:
            return self._clips[key]
        sample = {k: v[row] for k, v in self.batch.items() if k.startswith("context_")}
        one = {k: v[clip : clip + 1] for k, v in sample.items()}
        one.update(query_obs=torch.zeros(3, 28, 28, dtype=torch.uint8), instruction="")
        enc = self.model.builder.encode(one, False, ablation)
        (start, end) = enc.clip_spans[0]
        pre_ids, pre_kv, pre_next = self._preamble(row, enc.ids[:start])
        cache = DynamicCache(ddp_cache_data=[(k, v) for k, v in pre_kv])
        images = enc.images[:-1]  # the clip's own images (none for no_images placeholder)
        _, cache, next_pos = self.model._prefill(enc.ids[start:end], images, pre_next, cache)
        self._clips[key] = (enc.ids[start:end], _kv(cache, start), next_pos)
        return self._clips[key]

    @torch.no_grad()
    def _preamble(self, row: int, ids: list[int]) -> tuple[list[int], list, int]:
        key = (self.model.ablation, row)
        if key not in self._preambles:
            _, cache, next_pos = self.model._prefill(ids, [], 0, None)
            self._preambles[key] = (ids, _kv(cache, 0), next_pos)
        if self._preambles[key][0] != ids:
            raise ValueError("a clip's preamble differs from the row's: the prompt is not windowed")
        return self._preambles[key]

    def compute_all(self) -> None:
        """Every clip of every row (under the model's ablation), e.g. once per deployment."""
        if self.model.ablation == "no_context" or "context_start" not in self.batch:
            return
        for b, mask in enumerate(torch.as_tensor(self.batch["context_mask"]).tolist()):
            for c, keep in enumerate(mask):
                if keep:
                    self._clip(b, c)

    @torch.no_grad()
    def prefix(self, row: int, clips: list[int]) -> PrefixCache:
        """The PrefixCache of ``clips`` (pool indices, in order) of ``row``: concatenated."""
        from icwm.models.qwen.model import PrefixCache

        if len(clips) > self.model.builder.max_context:
            raise ValueError(
                f"{len(clips)} context clips exceed max_context={self.model.builder.max_context}"
            )
        parts = [self._clip(row, c) for c in clips]
        pre_ids, pre_kv, pre_next = self._preambles[(self.model.ablation, row)]
        layers = [
            (
                torch.cat([k, *(p[1][i][0] for p in parts)], 2),
                torch.cat([v, *(p[1][i][1] for p in parts)], 2),
            )
            for i, (k, v) in enumerate(pre_kv)
        ]
        ids = pre_ids + [t for p in parts for t in p[0]]
        next_pos = max(p[2] for p in parts)
        return PrefixCache(ids, DynamicCache(ddp_cache_data=layers), next_pos, self.model.ablation)


def parallel_prefixes(
    model: QwenActionModel, pool: ParallelPool, batch: dict[str, Any], index: torch.Tensor | None
) -> list[PrefixCache] | None:
    """One PrefixCache per row from ``pool`` for the clips ``index`` [B, n] (None: all)
    that ``batch['context_mask']`` keeps; None where no clip is in the prompt (the causal
    prefix is then the same)."""
    if model.ablation == "no_context" or "context_start" not in batch:
        return None
    out = []
    for b, sample in enumerate(batch_rows(_rows_only(batch))):
        n = len(sample["context_start"])
        chosen = list(range(n)) if index is None else index[b].tolist()
        mask = sample.get("context_mask")
        kept = [chosen[j] for j in range(n) if mask is None or bool(mask[j])]
        if not kept:
            return None
        out.append(pool.prefix(b, kept))
    return out


def _rows_only(batch: dict[str, Any]) -> dict[str, Any]:
    return {**batch, "query_obs": batch["context_start"]}  # batch_rows counts query_obs
