"""FAST: discrete cosine transform + byte-pair encoding of action chunks.

Encode a raw chunk a[T, D]:
  normalise (quantiles -> [-1, 1])  ->  DCT-II along time, orthonormal  ->  x scale  ->
  round  ->  flatten time-major ([T, D] row-major: every dim's lowest frequency first)  ->
  subtract min_token  ->  one character per integer  ->  BPE ids.
Decoding reverses every step. Smooth chunks put their energy in the first few
frequencies, so the tail is long runs of the same character (zero) that BPE merges.

Why the alphabet is known in advance: an orthonormal DCT preserves the L2 norm, so with
normalised values in [-1, 1] every coefficient satisfies |c_k| <= ||a[:, d]||_2 <= sqrt(T).
After scaling and rounding it lies in [-B, B] with B = ceil(sqrt(T) * scale). We put all
2B + 1 characters in the BPE's initial alphabet, so no chunk ever contains an unknown
character (the HF BPE model would silently drop one).

Reconstruction error: rounding changes each coefficient by at most 0.5 / scale, and the
inverse orthonormal DCT maps that to at most 0.5 * sqrt(T) / scale per element (in
normalised units; times the normaliser's half-range in raw units).

``FastTokenizer.from_processor_dir`` reads a published FAST processor directory
(``processor_config.json`` with scale / vocab_size / min_token, plus a BPE
``tokenizer.json``, typically byte-level); such a tokenizer expects actions that are
already normalised, so it has no normaliser of its own unless one is given.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer, decoders, models, trainers

from icwm.tokenizers.base import BaseTokenizer
from icwm.tokenizers.normalize import QuantileNormalizer

BPE_NAME = "tokenizer.json"


def coefficient_bound(time_horizon: int, scale: float) -> int:
    """Largest |rounded scaled DCT coefficient| of a chunk with values in [-1, 1]."""
    return math.ceil(math.sqrt(time_horizon) * scale)


class FastTokenizer(BaseTokenizer):
    kind: ClassVar[str] = "fast"

    def __init__(
        self,
        bpe: Tokenizer,
        *,
        scale: float,
        min_token: int,
        time_horizon: int,
        action_dim: int,
        normalizer: QuantileNormalizer | None,
        max_token: int | None = None,
    ) -> None:
        super().__init__(time_horizon, action_dim, normalizer)
        if scale <= 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        self.bpe = bpe
        self.scale = float(scale)
        self.min_token = int(min_token)
        self.max_token = None if max_token is None else int(max_token)

    @property
    def vocab_size(self) -> int:
        return self.bpe.get_vocab_size(with_added_tokens=True)

    # --- the DCT half, usable without BPE (tests, analysis) -------------------------------

    def chunk_to_coefficients(self, normalized: np.ndarray) -> np.ndarray:
        """[..., T, D] normalised -> [..., T*D] ints, time-major (lowest frequencies first)."""
        coeffs = dct(normalized, type=2, axis=-2, norm="ortho") * self.scale
        ints = np.rint(coeffs).astype(np.int64)
        ints = ints.reshape(*ints.shape[:-2], -1)
        # Only a published tokenizer fed un-normalised data can leave the range.
        return np.clip(ints, self.min_token, self.max_token)

    def coefficients_to_chunk(self, ints: np.ndarray) -> np.ndarray:
        """[..., T*D] ints -> [..., T, D] normalised."""
        ints = np.asarray(ints, dtype=np.float64)
        coeffs = ints.reshape(*ints.shape[:-1], self.time_horizon, self.action_dim)
        return idct(coeffs / self.scale, type=2, axis=-2, norm="ortho")

    # --- BaseTokenizer --------------------------------------------------------------------

    def _encode_normalized(self, chunk: np.ndarray) -> list[int]:
        return self._encode_normalized_batch(chunk[None])[0]

    def _encode_normalized_batch(self, chunks: np.ndarray) -> list[list[int]]:
        texts = [_to_text(ints, self.min_token) for ints in self.chunk_to_coefficients(chunks)]
        if len(texts) == 1:
            return [self.bpe.encode(texts[0]).ids]
        return [e.ids for e in self.bpe.encode_batch(texts)]

    def _decode_values(self, ids: list[int]) -> np.ndarray:
        return self._decode_values_batch([ids])[0]

    def _decode_values_batch(self, batch_ids: list[list[int]]) -> list[np.ndarray]:
        texts = self.bpe.decode_batch(batch_ids, skip_special_tokens=False)
        return [np.array([ord(c) for c in t], dtype=np.int64) + self.min_token for t in texts]

    def _values_to_chunk(self, values: np.ndarray) -> np.ndarray:
        return self.coefficients_to_chunk(values)

    # --- fitting --------------------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        chunks: np.ndarray,
        vocab_size: int = 1024,
        scale: float = 10.0,
        normalizer: QuantileNormalizer | None = None,
        min_frequency: int = 2,
    ) -> FastTokenizer:
        """Fit normaliser (unless given) and BPE on raw chunks [M, T, D].

        The BPE may stop short of ``vocab_size`` when the data has too few repeated pairs;
        ``vocab_size`` of the result is the real count.
        """
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim != 3 or len(chunks) == 0:
            raise ValueError(f"chunks must be a non-empty array [M, T, D], got {chunks.shape}")
        _, t, d = chunks.shape
        bound = coefficient_bound(t, scale)
        alphabet = [chr(i) for i in range(2 * bound + 1)]
        if vocab_size < len(alphabet):
            raise ValueError(
                f"vocab_size {vocab_size} is smaller than the {len(alphabet)} base symbols "
                f"that T={t}, scale={scale} need; raise vocab_size or lower scale"
            )
        normalizer = normalizer or QuantileNormalizer.fit(chunks)
        tok = cls(
            _empty_bpe(),
            scale=scale,
            min_token=-bound,
            max_token=bound,
            time_horizon=t,
            action_dim=d,
            normalizer=normalizer,
        )
        ints = tok.chunk_to_coefficients(normalizer.normalize(chunks))
        texts = [_to_text(row, tok.min_token) for row in ints]
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=min_frequency,
            initial_alphabet=alphabet,
            limit_alphabet=len(alphabet),
            special_tokens=[],
            show_progress=False,
        )
        tok.bpe.train_from_iterator(texts, trainer=trainer, length=len(texts))
        return tok

    # --- persistence ----------------------------------------------------------------------

    def _config(self) -> dict[str, Any]:
        return {
            "scale": self.scale,
            "vocab_size": self.vocab_size,
            "min_token": self.min_token,
            "max_token": self.max_token,
        }

    def _save_extra(self, directory: Path) -> None:
        self.bpe.save(str(directory / BPE_NAME))

    @classmethod
    def _from_config(cls, config: dict[str, Any], directory: Path) -> FastTokenizer:
        return cls.from_processor_dir(directory, config=config)

    @classmethod
    def from_processor_dir(
        cls,
        directory: str | Path,
        *,
        config: dict[str, Any] | None = None,
        time_horizon: int | None = None,
        action_dim: int | None = None,
        normalizer: QuantileNormalizer | None = None,
    ) -> FastTokenizer:
        """Load ours or a published FAST processor directory. The published config may
        leave ``time_horizon``/``action_dim`` null; pass them here then."""
        from icwm.tokenizers.base import read_config

        directory = Path(directory)
        config = config if config is not None else read_config(directory)
        missing = {"scale", "min_token"} - set(config)
        if missing:
            raise ValueError(f"{directory}: config lacks {sorted(missing)}; has {sorted(config)}")
        t = time_horizon or config.get("time_horizon")
        d = action_dim or config.get("action_dim")
        if not t or not d:
            raise ValueError(
                f"{directory}: config does not say time_horizon/action_dim "
                f"(got {config.get('time_horizon')}, {config.get('action_dim')}); pass them"
            )
        bpe_path = directory / BPE_NAME
        if not bpe_path.is_file():
            raise FileNotFoundError(f"{directory} has no {BPE_NAME} (the BPE model)")
        if normalizer is None and config.get("normalizer"):
            normalizer = QuantileNormalizer.from_dict(config["normalizer"])
        tok = cls(
            Tokenizer.from_file(str(bpe_path)),
            scale=float(config["scale"]),
            min_token=int(config["min_token"]),
            max_token=config.get("max_token"),
            time_horizon=int(t),
            action_dim=int(d),
            normalizer=normalizer,
        )
        declared = config.get("vocab_size")
        if declared is not None and int(declared) < tok.vocab_size:
            raise ValueError(
                f"{directory}: config vocab_size {declared} is smaller than the BPE "
                f"model's {tok.vocab_size} ids"
            )
        return tok


def _to_text(ints: np.ndarray, min_token: int) -> str:
    """[n] ints >= min_token -> one character each (the BPE's input)."""
    return "".join(map(chr, (ints - min_token).tolist()))


def _empty_bpe() -> Tokenizer:
    """A BPE over raw characters: no normaliser, no pre-tokeniser (the whole chunk is one
    word), and a decoder that joins tokens without spaces."""
    bpe = Tokenizer(models.BPE())
    bpe.decoder = decoders.Fuse()
    return bpe
