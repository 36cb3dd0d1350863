"""``ActionTokenizer``: the one contract every action tokenizer implements.

FAST and uniform binning (``icwm.tokenizers.base.BaseTokenizer``'s subclasses) and the
models' stand-ins (``icwm.models.uniform.UniformTokenizer``) all satisfy it; a model
reads ``vocab_size`` and calls ``encode`` while training, a policy calls ``decode``.

``strict`` is settled one way for all of them: ``decode(ids)`` is relaxed by default (a
wrong-length decode is padded with the tokenizer's neutral value or truncated, and
counted in ``decode_failures``); ``decode(ids, strict=True)`` raises
``TokenizerDecodeError`` instead. Torch-free and import-light.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np


class TokenizerDecodeError(ValueError):
    """Ids decoded to the wrong number of values (strict mode)."""


@runtime_checkable
class ActionTokenizer(Protocol):
    """Raw action chunks ``[T, D]`` <-> ids in ``0 .. vocab_size - 1`` (a model adds its
    own end token after them)."""

    vocab_size: int
    decode_failures: int  # relaxed decodes that had the wrong length (padded / truncated)

    def encode(self, chunk: np.ndarray) -> Sequence[int]:
        """[T, D] raw actions -> ids."""
        ...

    def decode(self, ids: Sequence[int], strict: bool = False) -> np.ndarray:
        """ids -> [T, D] raw actions; see the module docstring for ``strict``."""
        ...
