"""Uniform binning (RT-2 / OpenVLA style): each normalised value in [-1, 1] becomes one of
``n_bins`` equal-width bins, so a chunk a[T, D] is always exactly T*D ids (time-major).
The ids are shared across dimensions, so ``vocab_size == n_bins``.

Reconstruction error per element is at most half a bin width, 1 / n_bins normalised.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from icwm.tokenizers.base import BaseTokenizer
from icwm.tokenizers.normalize import QuantileNormalizer


class BinningTokenizer(BaseTokenizer):
    kind: ClassVar[str] = "binning"

    def __init__(
        self,
        *,
        time_horizon: int,
        action_dim: int,
        normalizer: QuantileNormalizer | None,
        n_bins: int = 256,
    ) -> None:
        super().__init__(time_horizon, action_dim, normalizer)
        if n_bins < 2:
            raise ValueError(f"n_bins must be >= 2, got {n_bins}")
        self.n_bins = int(n_bins)

    @property
    def vocab_size(self) -> int:
        return self.n_bins

    @property
    def pad_value(self) -> float:
        return float(self.n_bins // 2)  # the bin next to normalised 0: a no-op-ish action

    @classmethod
    def fit(
        cls, chunks: np.ndarray, n_bins: int = 256, normalizer: QuantileNormalizer | None = None
    ) -> BinningTokenizer:
        """Fit the normaliser (unless given) on raw chunks [M, T, D]."""
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim != 3 or len(chunks) == 0:
            raise ValueError(f"chunks must be a non-empty array [M, T, D], got {chunks.shape}")
        _, t, d = chunks.shape
        return cls(
            time_horizon=t,
            action_dim=d,
            normalizer=normalizer or QuantileNormalizer.fit(chunks),
            n_bins=n_bins,
        )

    def _encode_normalized(self, chunk: np.ndarray) -> list[int]:
        return self._encode_normalized_batch(chunk[None])[0]

    def _encode_normalized_batch(self, chunks: np.ndarray) -> list[list[int]]:
        scaled = (np.clip(chunks, -1.0, 1.0) + 1.0) * 0.5 * self.n_bins
        bins = np.clip(np.floor(scaled), 0, self.n_bins - 1).astype(np.int64)
        return bins.reshape(len(chunks), -1).tolist()

    def _decode_values(self, ids: list[int]) -> np.ndarray:
        return np.asarray(ids, dtype=np.float64)

    def _values_to_chunk(self, values: np.ndarray) -> np.ndarray:
        centres = (values + 0.5) / self.n_bins * 2.0 - 1.0
        return centres.reshape(*centres.shape[:-1], self.time_horizon, self.action_dim)

    def _config(self) -> dict[str, Any]:
        return {"n_bins": self.n_bins, "vocab_size": self.n_bins}

    @classmethod
    def _from_config(cls, config: dict[str, Any], directory: Path) -> BinningTokenizer:
        normalizer = config.get("normalizer")
        return cls(
            time_horizon=int(config["time_horizon"]),
            action_dim=int(config["action_dim"]),
            normalizer=QuantileNormalizer.from_dict(normalizer) if normalizer else None,
            n_bins=int(config.get("n_bins", 256)),
        )
