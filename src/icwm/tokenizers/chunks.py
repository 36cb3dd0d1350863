"""Cutting action sequences into the fixed-length chunks a tokenizer is fitted on."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def sliding_chunks(sequences: Sequence[np.ndarray], horizon: int, stride: int = 1) -> np.ndarray:
    """Every length-``horizon`` window, ``stride`` steps apart, of each sequence [L, D].

    Returns [M, horizon, D]. Sequences shorter than ``horizon`` contribute nothing; if
    none is long enough the error says so rather than returning an empty array.
    """
    if horizon < 1 or stride < 1:
        raise ValueError(f"horizon and stride must be >= 1, got {horizon}, {stride}")
    windows, dims = [], set()
    for i, seq in enumerate(sequences):
        seq = np.asarray(seq, dtype=np.float64)
        if seq.ndim != 2:
            raise ValueError(f"sequence {i} must be [L, D], got shape {seq.shape}")
        dims.add(seq.shape[1])
        if len(dims) > 1:
            raise ValueError(f"sequences disagree on action dim: {sorted(dims)}")
        if len(seq) < horizon:
            continue
        view = np.lib.stride_tricks.sliding_window_view(seq, horizon, axis=0)  # [n, D, T]
        windows.append(view[::stride].transpose(0, 2, 1))
    if not windows:
        longest = max((len(s) for s in sequences), default=0)
        raise ValueError(
            f"no sequence is at least {horizon} steps long (longest: {longest}); nothing to chunk"
        )
    return np.ascontiguousarray(np.concatenate(windows))
