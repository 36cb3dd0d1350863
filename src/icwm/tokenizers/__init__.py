"""Action tokenizers: FAST (DCT + BPE) and uniform binning behind one interface
(``ActionTokenizer``, ``icwm.tokenizers.protocol``; both subclass ``BaseTokenizer``).

tok = FastTokenizer.fit(chunks)          # chunks: raw actions [M, T, D]
ids = tok.encode(chunk)                  # [T, D] raw -> list[int] in [0, tok.vocab_size)
chunk = tok.decode(ids)                  # relaxed: pads/truncates, counts failures
tok.save(path); tok = load_tokenizer(path)
"""

from __future__ import annotations

import os
from pathlib import Path

from icwm.errors import UserError
from icwm.tokenizers.base import BaseTokenizer, read_config
from icwm.tokenizers.binning import BinningTokenizer
from icwm.tokenizers.chunks import sliding_chunks
from icwm.tokenizers.fast import FastTokenizer
from icwm.tokenizers.normalize import QuantileNormalizer
from icwm.tokenizers.protocol import ActionTokenizer, TokenizerDecodeError

KINDS: dict[str, type[BaseTokenizer]] = {"fast": FastTokenizer, "binning": BinningTokenizer}


def load_tokenizer(
    directory: str | os.PathLike,
    *,
    time_horizon: int | None = None,
    action_dim: int | None = None,
) -> BaseTokenizer:
    """Load a saved tokenizer, dispatching on its config's ``kind``. A config without
    ``kind`` is a published FAST processor directory; ``time_horizon``/``action_dim``
    fill in what such a config leaves null."""
    directory = Path(directory)
    config = read_config(directory)
    kind = config.get("kind", "fast")
    if kind not in KINDS:
        raise UserError(f"{directory}: unknown tokenizer kind {kind!r}; valid: {sorted(KINDS)}")
    if kind == "fast":
        return FastTokenizer.from_processor_dir(
            directory, config=config, time_horizon=time_horizon, action_dim=action_dim
        )
    return KINDS[kind].load(directory)


__all__ = [
    "KINDS",
    "ActionTokenizer",
    "BaseTokenizer",
    "BinningTokenizer",
    "FastTokenizer",
    "QuantileNormalizer",
    "TokenizerDecodeError",
    "load_tokenizer",
    "sliding_chunks",
]
