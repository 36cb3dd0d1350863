"""The small backbone's instruction reader: a word-level vocabulary plus numbers as values.

A word vocabulary built from the training instructions cannot represent a number it never
saw ("azimuth 45" when training used 30 and 60), and EXP's whole point is to read the
camera angle. So every number becomes one ``<num>`` token whose embedding is the ``<num>``
row plus an MLP of Fourier features of the value: nearby values get nearby embeddings, and
unseen values land between seen ones instead of on ``<unk>``.
"""

from __future__ import annotations

import math
import re

import torch
from torch import nn

PAD, UNK, NUM = "<pad>", "<unk>", "<num>"
SPECIALS = (PAD, UNK, NUM)
_WORD = re.compile(r"-?\d+(?:\.\d+)?|[a-z_]+")


def words_of(text: str) -> list[str]:
    """Lower-cased words and numbers, punctuation dropped."""
    return _WORD.findall(text.lower())


def _as_number(word: str) -> float | None:
    try:
        return float(word)
    except ValueError:
        return None


class WordTokenizer:
    """Deterministic word -> id map; ids 0..2 are <pad>, <unk>, <num>."""

    def __init__(self, vocab: tuple[str, ...]):
        words = [w for w in sorted(set(vocab)) if w not in SPECIALS]
        self.itos = list(SPECIALS) + words
        self.stoi = {w: i for i, w in enumerate(self.itos)}

    def __len__(self) -> int:
        return len(self.itos)

    def encode(self, texts: list[str], max_words: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> ids [B, max_words] long (0 = pad), values [B, max_words] float (0 unless <num>).

        Longer instructions keep their *last* ``max_words`` words, where EXP's camera text is.
        """
        ids = torch.zeros(len(texts), max_words, dtype=torch.long)
        values = torch.zeros(len(texts), max_words)
        for row, text in enumerate(texts):
            words = words_of(text)[-max_words:]
            for col, word in enumerate(words):
                number = _as_number(word)
                if number is not None:
                    ids[row, col], values[row, col] = self.stoi[NUM], number
                else:
                    ids[row, col] = self.stoi.get(word, self.stoi[UNK])
        return ids, values


class InstructionEmbedding(nn.Module):
    """(ids [B, W], values [B, W]) -> embeddings [B, W, d]."""

    def __init__(self, vocab_size: int, d_model: int, n_frequencies: int):
        super().__init__()
        self.word = nn.Embedding(vocab_size, d_model)
        # Periods 360/k degrees: angles wrap (0 == 360); a plain scaled value keeps the
        # ordering for numbers that are not angles.
        self.register_buffer(
            "frequencies", torch.arange(1, n_frequencies + 1) * (2 * math.pi / 360.0), False
        )
        self.number = nn.Sequential(
            nn.Linear(2 * n_frequencies + 1, d_model), nn.GELU(), nn.Linear(d_model, d_model)
        )
        self.num_id = SPECIALS.index(NUM)

    def forward(self, ids: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        phase = values[..., None] * self.frequencies
        features = torch.cat([phase.sin(), phase.cos(), values[..., None] / 360.0], dim=-1)
        is_num = (ids == self.num_id)[..., None].to(features.dtype)
        return self.word(ids) + is_num * self.number(features)


def camera_text(azimuth_deg: float, elevation_deg: float) -> str:
    """The EXP oracle's words, appended to the instruction as the paper does."""
    return f"camera azimuth {azimuth_deg:g} elevation {elevation_deg:g}"
