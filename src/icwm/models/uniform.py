"""UniformTokenizer: a stand-in action tokenizer for model tests and benchmarks.

Uniform bins per value in [-1, 1], time-major, so the models' tests and ``icwm bench
latency`` do not depend on ``icwm.tokenizers``. The synthetic task that trains on it is
``icwm.train.synthetic``.
"""

from __future__ import annotations

import numpy as np

from icwm.types import ACTION_DIM


class UniformTokenizer:
    """Stand-in action tokenizer (``n_bins`` bins per value in [-1, 1], time-major), so the
    model's tests do not depend on ``icwm.tokenizers``."""

    def __init__(self, chunk: int, n_bins: int = 21):
        self.chunk, self.vocab_size = chunk, n_bins
        self.decode_failures = 0  # the ActionTokenizer contract (icwm.tokenizers.protocol)

    def encode(self, chunk: np.ndarray) -> list[int]:
        scaled = (np.clip(chunk, -1, 1) + 1) / 2 * (self.vocab_size - 1)
        return np.rint(scaled).astype(int).ravel().tolist()

    def decode(self, ids, strict: bool = False) -> np.ndarray:
        values = np.zeros(self.chunk * ACTION_DIM)
        if len(ids) != len(values):
            if strict:
                from icwm.tokenizers.protocol import TokenizerDecodeError

                raise TokenizerDecodeError(f"{len(ids)} ids, expected {len(values)}")
            self.decode_failures += 1  # relaxed: zero-padded / truncated
        ids = np.asarray(ids[: len(values)], dtype=float)
        values[: len(ids)] = ids / (self.vocab_size - 1) * 2 - 1
        return values.reshape(self.chunk, ACTION_DIM)
