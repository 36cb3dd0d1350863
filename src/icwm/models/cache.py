"""The context cache: what depends only on the context clips, kept while they are fixed.

Two levels, matching the two context policies:

- *hold* one sample of N clips for the episode: ``ContextCache`` keeps the clip tokens and
  the transformer's per-layer key/value prefix; every step then only runs the query part.
- *resample* N clips from the probe pool at every step (the paper): encode the whole pool
  once (``model.encode_context`` on all M pool clips) and ``select`` N of them per step.
  With ``context_attention="per_clip"`` a clip's keys/values depend on that clip alone, so
  the selection gathers them and nothing is recomputed; with ``"causal"`` the selection
  keeps the per-clip encodings and the prefix is recomputed (``kv`` becomes None).
"""

from __future__ import annotations

import dataclasses

import torch

from icwm.models.transformer import KV, concat_kv


@dataclasses.dataclass
class ContextCache:
    clip_tokens: torch.Tensor  # [B, N, tokens_per_clip, d] transformer inputs of each clip
    clip_valid: torch.Tensor  # [B, N] bool, False for padding clips
    kv: list[KV] | None  # per layer ([B, H, N * tokens_per_clip, hd],) * 2; None: not run yet
    per_clip: bool  # whether kv of a clip is independent of the other clips
    # SmallBackboneConfig.context_calibration / context_jacobian: each clip's feature motion
    # [B, N, F] and summed commanded motion [B, N, 6] (icwm.models.calibration); else None.
    clip_motion: torch.Tensor | None = None
    clip_moves: torch.Tensor | None = None

    @property
    def n_clips(self) -> int:
        return self.clip_tokens.shape[1]

    @property
    def token_valid(self) -> torch.Tensor:
        """[B, N * tokens_per_clip] bool."""
        tpc = self.clip_tokens.shape[2]
        return self.clip_valid.repeat_interleave(tpc, dim=1)

    def select(self, clip_index: torch.Tensor) -> ContextCache:
        """Clips ``clip_index`` [B, n] (or [n], shared by all rows) of this cache."""
        b, _, tpc, d = self.clip_tokens.shape
        if clip_index.dim() == 1:
            clip_index = clip_index[None].expand(b, -1)
        if clip_index.shape[0] != b:
            raise ValueError(f"clip_index has {clip_index.shape[0]} rows, the cache has {b}")
        n = clip_index.shape[1]
        tokens = self.clip_tokens.gather(1, clip_index[:, :, None, None].expand(b, n, tpc, d))
        valid = self.clip_valid.gather(1, clip_index)
        motion, moves = (
            None if x is None else x.gather(1, clip_index[:, :, None].expand(-1, -1, x.shape[2]))
            for x in (self.clip_motion, self.clip_moves)
        )
        kv = None
        if self.per_clip and self.kv is not None:
            kv = [
                (self._gather_kv(k, clip_index), self._gather_kv(v, clip_index)) for k, v in self.kv
            ]
        return ContextCache(tokens, valid, kv, self.per_clip, motion, moves)

    def _gather_kv(self, x: torch.Tensor, clip_index: torch.Tensor) -> torch.Tensor:
        b, h, _, hd = x.shape
        tpc, n = self.clip_tokens.shape[2], clip_index.shape[1]
        per_clip = x.view(b, h, self.n_clips, tpc, hd)
        index = clip_index[:, None, :, None, None].expand(b, h, n, tpc, hd)
        return per_clip.gather(2, index).reshape(b, h, n * tpc, hd)

    @classmethod
    def concat(cls, parts: list[ContextCache]) -> ContextCache | None:
        """Caches of consecutive clip slices joined into one (exact with per-clip attention
        only: a causal prefix depends on the clips before it, so None then)."""
        if not all(p.per_clip and p.kv is not None for p in parts):
            return None
        kv = parts[0].kv
        for part in parts[1:]:
            kv = concat_kv(kv, part.kv)
        motion, moves = (
            None if any(getattr(p, f) is None for p in parts)
            else torch.cat([getattr(p, f) for p in parts], 1)
            for f in ("clip_motion", "clip_moves")
        )  # fmt: skip
        return cls(
            torch.cat([p.clip_tokens for p in parts], 1),
            torch.cat([p.clip_valid for p in parts], 1),
            kv,
            True,
            motion,
            moves,
        )

    def expand(self, batch_size: int) -> ContextCache:
        """A batch-1 cache broadcast to ``batch_size`` rows (one deployment, many queries)."""
        if self.clip_tokens.shape[0] == batch_size:
            return self
        if self.clip_tokens.shape[0] != 1:
            raise ValueError(
                f"cache has batch {self.clip_tokens.shape[0]}, the query batch {batch_size}"
            )
        kv = (
            None
            if self.kv is None
            else [
                (k.expand(batch_size, -1, -1, -1), v.expand(batch_size, -1, -1, -1))
                for k, v in self.kv
            ]
        )
        motion, moves = (
            None if x is None else x.expand(batch_size, -1, -1)
            for x in (self.clip_motion, self.clip_moves)
        )
        return ContextCache(
            self.clip_tokens.expand(batch_size, -1, -1, -1),
            self.clip_valid.expand(batch_size, -1),
            kv,
            self.per_clip,
            motion,
            moves,
        )
