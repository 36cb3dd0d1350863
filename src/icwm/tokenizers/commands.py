"""``icwm tokenizer fit`` and ``icwm tokenizer stats``.

Actions come from an icwm dataset directory (``--dataset``, read through
``icwm.data.store.read_action_sequences``) or from an ``.npz`` file (``--actions``)
holding one or more arrays [L, D] (or [E, L, D]) of raw action sequences.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from icwm.errors import UserError, check_min
from icwm.hashing import hashed_if_set, not_hashed
from icwm.tokenizers.base import BaseTokenizer
from icwm.tokenizers.chunks import sliding_chunks


@dataclasses.dataclass(frozen=True)
class FitConfig:
    out: Path = not_hashed()
    """directory to write the tokenizer to (replaced atomically)"""
    dataset: Path | None = not_hashed(None)
    """an icwm dataset directory"""
    actions: Path | None = None
    """an .npz of raw action sequences [L, D] (alternative to --dataset)"""
    kind: Literal["fast", "binning"] = "fast"
    vocab_size: int = 1024
    """BPE vocabulary size (fast only)"""
    scale: float = 10.0
    """DCT coefficient scale before rounding (fast only)"""
    n_bins: int = 256
    """bins per dimension (binning only)"""
    chunk: int = 5
    """time horizon T of a chunk"""
    stride: int = 1
    """steps between consecutive chunk windows"""
    normalize: Literal["quantile", "unit"] = "quantile"
    """quantile: per-dim [q, 1-q] quantiles -> [-1, 1], beyond clipped (FAST's default);
    unit: the action space's own [-1, 1] for every dim, so no valid action is clipped"""
    quantile: float = 0.01
    """q for --normalize quantile; 0 uses min/max"""
    yaw_azimuths: tuple[float, ...] = hashed_if_set(())
    """fit on the chunks in these cameras' yaw frames (degrees; chunk i turned by minus
    azimuth i mod n), as a ``--model.small.action-frame camera_yaw`` policy predicts them
    (the pipeline sets its training cameras'); empty: the world frame"""

    def __post_init__(self) -> None:
        if not 0.0 <= self.quantile < 0.5:
            raise UserError(f"--quantile must be in [0, 0.5), got {self.quantile}")
        for name, lo in (("vocab_size", 2), ("n_bins", 2), ("chunk", 1), ("stride", 1)):
            check_min("FitConfig", name, getattr(self, name), lo)
        if not self.scale > 0:
            raise UserError(f"FitConfig.scale must be > 0, got {self.scale}")


@dataclasses.dataclass(frozen=True)
class StatsConfig:
    tokenizer: Path
    """a tokenizer directory written by ``icwm tokenizer fit``"""
    dataset: Path | None = None
    actions: Path | None = None
    stride: int = 1
    max_chunks: int | None = None
    """evaluate at most this many chunks (evenly spaced), for a quick look"""

    def __post_init__(self) -> None:
        check_min("StatsConfig", "stride", self.stride, 1)
        if self.max_chunks is not None:
            check_min("StatsConfig", "max_chunks", self.max_chunks, 1)


def load_action_sequences(dataset: Path | None, actions: Path | None) -> list[np.ndarray]:
    """Raw action sequences [L, D] from exactly one of ``dataset`` / ``actions``."""
    if (dataset is None) == (actions is None):
        raise SystemExit("give exactly one of --dataset DIR or --actions FILE.npz")
    if dataset is not None:
        try:
            from icwm.data.store import read_action_sequences
        except ImportError as e:
            raise SystemExit(
                f"reading --dataset needs icwm.data.store ({e}); use --actions FILE.npz"
            ) from e
        return [np.asarray(s, dtype=np.float64) for s in read_action_sequences(dataset)]
    if not actions.is_file():
        raise SystemExit(f"--actions {actions}: no such file")
    sequences = []
    with np.load(actions) as npz:
        for key in npz.files:
            arr = np.asarray(npz[key], dtype=np.float64)
            if arr.ndim == 2:
                sequences.append(arr)
            elif arr.ndim == 3:
                sequences.extend(arr)
            else:
                raise SystemExit(
                    f"--actions {actions}: array {key!r} has shape {arr.shape}; "
                    "expected [L, D] or [E, L, D]"
                )
    if not sequences:
        raise SystemExit(f"--actions {actions}: the file holds no arrays")
    return sequences


def fit(cfg: FitConfig) -> None:
    """Fit a FAST (or binning) tokenizer on a dataset's action chunks and save it."""
    from icwm.tokenizers.binning import BinningTokenizer
    from icwm.tokenizers.fast import FastTokenizer
    from icwm.tokenizers.normalize import QuantileNormalizer

    if not 0.0 <= cfg.quantile < 0.5:
        raise SystemExit(f"--quantile must be in [0, 0.5), got {cfg.quantile}")
    sequences = load_action_sequences(cfg.dataset, cfg.actions)
    chunks = sliding_chunks(sequences, cfg.chunk, cfg.stride)
    if cfg.yaw_azimuths:
        chunks = yaw_frame_chunks(chunks, cfg.yaw_azimuths)
    fixed = (-1.0, 1.0) if cfg.normalize == "unit" else None
    normalizer = QuantileNormalizer.fit(chunks, cfg.quantile, 1.0 - cfg.quantile, fixed)
    print(
        f"fitting {cfg.kind} on {len(chunks)} chunks of {chunks.shape[1:]} "
        f"from {len(sequences)} sequences"
    )
    tok: BaseTokenizer
    if cfg.kind == "fast":
        tok = FastTokenizer.fit(
            chunks, vocab_size=cfg.vocab_size, scale=cfg.scale, normalizer=normalizer
        )
        if tok.vocab_size < cfg.vocab_size:
            print(f"note: BPE stopped at {tok.vocab_size} ids (< {cfg.vocab_size} requested)")
    else:
        tok = BinningTokenizer.fit(chunks, n_bins=cfg.n_bins, normalizer=normalizer)
    tok.save(cfg.out)
    print(f"saved to {cfg.out} (vocab {tok.vocab_size})")
    print(format_stats(measure(tok, chunks)))


def yaw_frame_chunks(chunks: np.ndarray, azimuths: tuple[float, ...]) -> np.ndarray:
    """Chunks [M, T, 7] in cameras' yaw frames: chunk i turned by minus ``azimuths[i mod
    n]`` (degrees) about z (``icwm.geometry.actions_about_z``)."""
    from icwm.geometry import actions_about_z

    if chunks.shape[-1] != 7:
        raise UserError(
            f"yaw_azimuths turns 7-dim actions (translation, rotation, gripper); these "
            f"chunks have {chunks.shape[-1]} dims"
        )
    turn = np.radians(np.resize(np.asarray(azimuths, dtype=np.float64), len(chunks)))
    return actions_about_z(chunks, -turn).astype(chunks.dtype)


def measure(tok: BaseTokenizer, chunks: np.ndarray) -> dict[str, float]:
    """Tokens per chunk, raw-unit reconstruction error and relaxed-decode failures over
    chunks [M, T, D]. Resets the tokenizer's failure counters."""
    tok.decode_calls = tok.decode_failures = 0
    lengths, errors = [], []
    for c in tqdm(chunks, desc="tokenize", unit="chunk", leave=False, mininterval=1.0):
        ids = tok.encode(c)
        lengths.append(len(ids))
        errors.append(np.abs(tok.decode(ids) - c))
    lengths_arr, err = np.asarray(lengths), np.stack(errors)
    clipped = 0.0
    if tok.normalizer is not None:  # values beyond q01/q99 are clipped: error by design
        low, high = np.asarray(tok.normalizer.low), np.asarray(tok.normalizer.high)
        clipped = float(((chunks < low) | (chunks > high)).mean())
    return {
        "chunks": len(chunks),
        "values/chunk": int(np.prod(chunks.shape[1:])),
        "vocab": tok.vocab_size,
        "tokens mean": float(lengths_arr.mean()),
        "tokens p95": float(np.percentile(lengths_arr, 95)),
        "tokens max": int(lengths_arr.max()),
        "abs err mean": float(err.mean()),
        "abs err max": float(err.max()),
        "abs err max/dim": " ".join(f"{v:.3g}" for v in err.max(axis=(0, 1))),
        "clipped values %": 100.0 * clipped,
        "decode failures": tok.decode_failures,
    }


def format_stats(stats: dict[str, float]) -> str:
    width = max(len(k) for k in stats)
    rows = []
    for k, v in stats.items():
        text = f"{v:.4g}" if isinstance(v, float) else str(v)
        rows.append(f"  {k:<{width}}  {text}")
    return "\n".join(rows)


def stats(cfg: StatsConfig) -> None:
    """Tokens per chunk, reconstruction error (raw units) and decode failures."""
    from icwm.tokenizers import load_tokenizer

    tok = load_tokenizer(cfg.tokenizer)
    sequences = load_action_sequences(cfg.dataset, cfg.actions)
    chunks = sliding_chunks(sequences, tok.time_horizon, cfg.stride)
    if chunks.shape[2] != tok.action_dim:
        raise SystemExit(
            f"the data has {chunks.shape[2]}-D actions, the tokenizer expects {tok.action_dim}"
        )
    if cfg.max_chunks is not None and len(chunks) > cfg.max_chunks:
        chunks = chunks[np.linspace(0, len(chunks) - 1, cfg.max_chunks).astype(int)]
    print(f"{tok.kind} tokenizer {cfg.tokenizer} on {len(chunks)} chunks {chunks.shape[1:]}")
    print(format_stats(measure(tok, chunks)))


__all__ = ["FitConfig", "StatsConfig", "fit", "measure", "stats"]
