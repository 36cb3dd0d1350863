"""Per-dimension quantile normalisation of raw actions to [-1, 1].

Quantiles (q01, q99) rather than min/max so that a few outlier steps do not squash the
bulk of the data into a handful of DCT levels. Values outside the quantile range are
clipped, which is what bounds the DCT coefficients (see ``fast.py``).

The gripper of our data is binary (-1 open, +1 close). Two things keep it intact:
- if q01 == q99 (one value holds more than 98% of the steps) we fall back to min/max, and
  a truly constant dimension gets a unit half-range so nothing is divided by zero;
- a dimension that takes exactly two values in the fit data is remembered as binary and
  ``denormalize`` snaps it back to the nearer of the two levels, so a decoded gripper is
  always a valid command.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np

_EPS = 1e-8


@dataclasses.dataclass(frozen=True)
class QuantileNormalizer:
    """low/high: [D] raw values mapped to -1/+1; binary_levels: per dim (lo, hi) or None."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    binary_levels: tuple[tuple[float, float] | None, ...] = ()

    def __post_init__(self) -> None:
        if len(self.low) != len(self.high):
            raise ValueError(f"low has {len(self.low)} dims but high has {len(self.high)}")
        if any(h - lo <= 0 for lo, h in zip(self.low, self.high, strict=True)):
            raise ValueError(f"every high must exceed its low, got low={self.low} high={self.high}")
        if self.binary_levels and len(self.binary_levels) != len(self.low):
            raise ValueError(
                f"binary_levels has {len(self.binary_levels)} entries, expected {len(self.low)}"
            )

    @property
    def action_dim(self) -> int:
        return len(self.low)

    @functools.cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) as [D] arrays, built once: per-call conversion dominated encode."""
        return np.asarray(self.low), np.asarray(self.high)

    @classmethod
    def fit(
        cls,
        actions: np.ndarray,
        q_low: float = 0.01,
        q_high: float = 0.99,
        fixed_range: tuple[float, float] | None = None,
    ) -> QuantileNormalizer:
        """Fit from raw actions of shape [..., D] (all leading axes are pooled).

        ``fixed_range=(lo, hi)`` maps that range for every dim instead of the quantiles
        (e.g. the action space's own [-1, 1]: nothing the env accepts is ever clipped);
        binary dims are still detected from the data.
        """
        flat = np.asarray(actions, dtype=np.float64)
        if flat.ndim < 1 or flat.size == 0:
            raise ValueError(f"need a non-empty array [..., D] to fit, got shape {flat.shape}")
        flat = flat.reshape(-1, flat.shape[-1])
        if not np.isfinite(flat).all():
            raise ValueError("actions contain NaN or inf; clean the data before fitting")
        low = np.quantile(flat, q_low, axis=0)
        high = np.quantile(flat, q_high, axis=0)
        lo_all, hi_all = flat.min(axis=0), flat.max(axis=0)
        levels: list[tuple[float, float] | None] = []
        for d in range(flat.shape[1]):
            if high[d] - low[d] < _EPS:  # one value dominates: use the full range instead
                low[d], high[d] = lo_all[d], hi_all[d]
            if high[d] - low[d] < _EPS:  # constant: unit half-range around it
                low[d], high[d] = low[d] - 1.0, high[d] + 1.0
            if fixed_range is not None:
                low[d], high[d] = fixed_range
            values = np.unique(flat[:, d])
            levels.append((float(values[0]), float(values[1])) if len(values) == 2 else None)
        return cls(
            low=tuple(float(v) for v in low),
            high=tuple(float(v) for v in high),
            binary_levels=tuple(levels),
        )

    def _check(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 1 or x.shape[-1] != self.action_dim:
            raise ValueError(f"expected actions [..., {self.action_dim}], got shape {x.shape}")
        return x

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Raw [..., D] -> [-1, 1] (clipped), float64."""
        x = self._check(x)
        low, high = self._arrays
        return np.clip(2.0 * (x - low) / (high - low) - 1.0, -1.0, 1.0)

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        """[-1, 1] [..., D] -> raw units; binary dimensions snap to their nearer level."""
        y = self._check(y)
        low, high = self._arrays
        x = (np.clip(y, -1.0, 1.0) + 1.0) * 0.5 * (high - low) + low
        for d, levels in enumerate(self.binary_levels):
            if levels is not None:
                lo, hi = levels
                x[..., d] = np.where(x[..., d] >= 0.5 * (lo + hi), hi, lo)
        return x

    def half_range(self) -> np.ndarray:
        """[D] raw units per normalised unit: a normalised error e is e * half_range raw."""
        return 0.5 * (np.asarray(self.high) - np.asarray(self.low))

    def to_dict(self) -> dict[str, Any]:
        return {
            "low": list(self.low),
            "high": list(self.high),
            "binary_levels": [list(v) if v is not None else None for v in self.binary_levels],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> QuantileNormalizer:
        missing = {"low", "high"} - set(d)
        if missing:
            raise ValueError(f"normalizer dict lacks {sorted(missing)}; has {sorted(d)}")
        levels = d.get("binary_levels") or ()
        return cls(
            low=tuple(float(v) for v in d["low"]),
            high=tuple(float(v) for v in d["high"]),
            binary_levels=tuple(
                (float(v[0]), float(v[1])) if v is not None else None for v in levels
            ),
        )
