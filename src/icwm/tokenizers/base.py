"""``BaseTokenizer``: the implementation FAST and uniform binning share.

A tokenizer turns one raw action chunk ``a[T, D]`` into a list of integer ids in
``[0, vocab_size)`` and back. Normalisation lives inside it (saved in its directory), so
the model holds one object and never sees normalised actions.

Decoding is where a generative model can go wrong: the ids it emits may decode to a
number of values other than ``T * D``. ``strict`` decoding raises
``TokenizerDecodeError``; relaxed decoding (the default, what the policy uses) pads with
the tokenizer's neutral value or truncates, and counts the event in ``decode_failures``
so the failure rate can be reported (``decode_failures / decode_calls``). The contract
itself (what models and policies may rely on) is ``icwm.tokenizers.protocol``.
"""

from __future__ import annotations

import abc
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from icwm.errors import MissingPathError, UserError
from icwm.tokenizers.normalize import QuantileNormalizer
from icwm.tokenizers.protocol import TokenizerDecodeError

__all__ = ["CONFIG_NAME", "BaseTokenizer", "TokenizerDecodeError", "read_config"]

CONFIG_NAME = "processor_config.json"  # the published FAST processor's file name


class BaseTokenizer(abc.ABC):
    """Implements ``icwm.tokenizers.protocol.ActionTokenizer`` plus batching, id checks,
    normalisation and persistence; a subclass supplies the id <-> value mapping."""

    kind: ClassVar[str]

    def __init__(
        self, time_horizon: int, action_dim: int, normalizer: QuantileNormalizer | None
    ) -> None:
        if time_horizon < 1 or action_dim < 1:
            raise ValueError(
                f"time_horizon and action_dim must be >= 1, got {time_horizon}, {action_dim}"
            )
        if normalizer is not None and normalizer.action_dim != action_dim:
            raise ValueError(
                f"normalizer has {normalizer.action_dim} dims but action_dim is {action_dim}"
            )
        self.time_horizon = int(time_horizon)
        self.action_dim = int(action_dim)
        self.normalizer = normalizer
        self.decode_calls = 0
        self.decode_failures = 0

    # --- what a subclass provides -------------------------------------------------------

    @property
    @abc.abstractmethod
    def vocab_size(self) -> int:
        """Number of action ids; valid ids are 0 .. vocab_size - 1."""

    @abc.abstractmethod
    def _encode_normalized(self, chunk: np.ndarray) -> list[int]:
        """chunk: [T, D] float64 in normalised units -> ids."""

    @abc.abstractmethod
    def _decode_values(self, ids: list[int]) -> np.ndarray:
        """ids -> flat [n] values in the tokenizer's own units (n may differ from T*D)."""

    @abc.abstractmethod
    def _values_to_chunk(self, values: np.ndarray) -> np.ndarray:
        """[B, T*D] values -> [B, T, D] float64 in normalised units."""

    @property
    def pad_value(self) -> float:
        """The neutral value (in ``_decode_values`` units) that pads a short decode."""
        return 0.0

    @abc.abstractmethod
    def _config(self) -> dict[str, Any]:
        """JSON-able fields saved next to ``kind`` and the normalizer."""

    def _save_extra(self, directory: Path) -> None:  # noqa: B027 (optional hook)
        """Write any files besides the config (e.g. ``tokenizer.json``)."""

    @classmethod
    @abc.abstractmethod
    def _from_config(cls, config: dict[str, Any], directory: Path) -> BaseTokenizer: ...

    # --- the public interface -----------------------------------------------------------

    @property
    def expected_shape(self) -> tuple[int, int]:
        return (self.time_horizon, self.action_dim)

    @property
    def max_ids_per_chunk(self) -> int:
        """Upper bound on len(encode(chunk)): T*D (FAST's BPE only ever merges characters,
        one per value). A generation budget for the model."""
        return self.time_horizon * self.action_dim

    @property
    def decode_failure_rate(self) -> float:
        return self.decode_failures / self.decode_calls if self.decode_calls else 0.0

    def encode(self, chunk: np.ndarray) -> list[int]:
        """Raw actions [T, D] -> ids."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.shape != self.expected_shape:
            raise ValueError(
                f"expected an action chunk of shape (T, D) = {self.expected_shape}, "
                f"got {chunk.shape}"
            )
        return self.batch_encode(chunk[None])[0]

    def decode(self, ids: Sequence[int], strict: bool = False) -> np.ndarray:
        """ids -> raw actions [T, D] (float64). See the module docstring for ``strict``."""
        return self.batch_decode([ids], strict=strict)[0]

    def batch_encode(self, chunks: np.ndarray) -> list[list[int]]:
        """[B, T, D] raw -> B id lists (lengths may differ)."""
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim != 3 or chunks.shape[1:] != self.expected_shape:
            raise ValueError(
                f"expected action chunks of shape (B, T, D) with (T, D) = "
                f"{self.expected_shape}, got {chunks.shape}"
            )
        if not np.isfinite(chunks).all():
            raise ValueError("action chunk contains NaN or inf")
        normalized = chunks if self.normalizer is None else self.normalizer.normalize(chunks)
        return self._encode_normalized_batch(normalized)

    def _encode_normalized_batch(self, chunks: np.ndarray) -> list[list[int]]:
        """[B, T, D] normalised -> ids per chunk; override to vectorise."""
        return [self._encode_normalized(c) for c in chunks]

    def batch_decode(self, batch_ids: Sequence[Sequence[int]], strict: bool = False) -> np.ndarray:
        """B id lists -> raw actions [B, T, D] (float64)."""
        checked = [self._check_ids(ids) for ids in batch_ids]
        expected = self.time_horizon * self.action_dim
        values = np.full((len(checked), expected), self.pad_value)
        for row, decoded in enumerate(self._decode_values_batch(checked)):
            self.decode_calls += 1
            if len(decoded) != expected:
                if strict:
                    raise TokenizerDecodeError(
                        f"ids decoded to {len(decoded)} values, expected T*D = {expected} "
                        f"(T={self.time_horizon}, D={self.action_dim})"
                    )
                self.decode_failures += 1  # relaxed: pad with pad_value / truncate
            n = min(len(decoded), expected)
            values[row, :n] = decoded[:n]
        normalized = self._values_to_chunk(values)
        return normalized if self.normalizer is None else self.normalizer.denormalize(normalized)

    def _decode_values_batch(self, batch_ids: list[list[int]]) -> list[np.ndarray]:
        """Per row: flat decoded values; override to vectorise."""
        return [self._decode_values(ids) for ids in batch_ids]

    def _check_ids(self, ids: Sequence[int]) -> list[int]:
        if isinstance(ids, np.ndarray):
            if ids.ndim != 1:
                raise ValueError(f"ids must be a flat sequence, got an array of shape {ids.shape}")
            ids = ids.tolist()
        out = []
        for pos, i in enumerate(ids):
            if isinstance(i, bool) or not isinstance(i, int | np.integer):
                raise ValueError(f"id at position {pos} is {i!r} ({type(i).__name__}), not an int")
            if not 0 <= i < self.vocab_size:
                raise ValueError(
                    f"id at position {pos} is {int(i)}, outside the valid range "
                    f"0..{self.vocab_size - 1}"
                )
            out.append(int(i))
        return out

    # --- persistence ----------------------------------------------------------------------

    def save(self, directory: str | os.PathLike) -> Path:
        """Write the tokenizer to ``directory`` atomically (temp dir, then rename)."""
        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
        try:
            config = {
                "kind": self.kind,
                "time_horizon": self.time_horizon,
                "action_dim": self.action_dim,
                **self._config(),
                "normalizer": self.normalizer.to_dict() if self.normalizer else None,
            }
            (tmp / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n")
            self._save_extra(tmp)
            _replace_dir(tmp, directory)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike) -> BaseTokenizer:
        directory = Path(directory)
        config = read_config(directory)
        kind = config.get("kind", "fast")
        if kind != cls.kind:
            raise UserError(f"{directory} holds a {kind!r} tokenizer, not {cls.kind!r}")
        return cls._from_config(config, directory)


def read_config(directory: Path) -> dict[str, Any]:
    """The tokenizer config: ours or a published processor's (same file, or the older
    ``preprocessor_config.json`` name)."""
    if not directory.is_dir():
        raise MissingPathError(f"tokenizer directory {directory} does not exist")
    for name in (CONFIG_NAME, "preprocessor_config.json"):
        path = directory / name
        if path.is_file():
            try:
                config = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise UserError(f"{path} is not valid JSON ({e})") from None
            if not isinstance(config, dict):
                raise UserError(f"{path} must hold a JSON object, not {type(config).__name__}")
            return config
    raise MissingPathError(
        f"{directory} has no {CONFIG_NAME} or preprocessor_config.json; "
        f"it holds {sorted(p.name for p in directory.iterdir())}"
    )


def _replace_dir(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``; an existing ``dst`` is moved aside first and removed after,
    so a reader sees either the old or the new tokenizer, never a half-written one."""
    if not dst.exists():
        os.replace(src, dst)
        return
    old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
    os.replace(dst, old)
    os.replace(src, dst)
    shutil.rmtree(old, ignore_errors=True)
