"""The FAST action vocabulary inside the Qwen tokenizer.

Action id k (0 .. V-1 of the icwm action tokenizer) is the added special token
``<robot_action_k>``; ``<robot_action_end>`` closes an action sequence. The embedding
matrix grows to hold them (Qwen2.5-VL-3B has 151,936 rows for 151,665 tokens, so 2,049
new tokens need a resize).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import torch

from icwm.models.qwen.config import ACTION_END_TOKEN, ACTION_TOKEN


@dataclasses.dataclass(frozen=True)
class ActionVocab:
    """Maps action ids <-> Qwen token ids.

    token_ids: [V] long, token id of action id k
    end_id:    token id of the end-of-action token
    """

    token_ids: torch.Tensor
    end_id: int

    @property
    def size(self) -> int:
        return len(self.token_ids)

    @property
    def allowed_ids(self) -> torch.Tensor:
        """[V + 1] the token ids generation may emit (actions, then the end token)."""
        return torch.cat([self.token_ids, torch.tensor([self.end_id])])

    def to_tokens(self, action_ids: Sequence[int]) -> list[int]:
        ids = torch.as_tensor(list(action_ids), dtype=torch.long)
        if len(ids) and (ids.min() < 0 or ids.max() >= self.size):
            bad = ids[(ids < 0) | (ids >= self.size)][0].item()
            raise ValueError(f"action id {bad} outside the action vocabulary 0..{self.size - 1}")
        return self.token_ids[ids].tolist()

    def to_actions(self, token_ids: Sequence[int]) -> list[int]:
        """Token ids -> action ids; raises on a token that is not an action token."""
        lookup = {int(t): k for k, t in enumerate(self.token_ids.tolist())}
        out = []
        for t in token_ids:
            if int(t) not in lookup:
                raise ValueError(f"token id {int(t)} is not an action token")
            out.append(lookup[int(t)])
        return out


def add_action_tokens(tokenizer: Any, vocab_size: int) -> ActionVocab:
    """Add ``<robot_action_0..V-1>`` and the end token to a HF tokenizer (no-op for tokens it
    already has, e.g. a checkpoint saved after fine-tuning) and return their ids."""
    if vocab_size < 1:
        raise ValueError(f"action vocab_size must be >= 1, got {vocab_size}")
    names = [ACTION_TOKEN.format(k) for k in range(vocab_size)] + [ACTION_END_TOKEN]
    tokenizer.add_tokens(names, special_tokens=True)
    ids = tokenizer.convert_tokens_to_ids(names)
    unk = getattr(tokenizer, "unk_token_id", None)
    if any(i is None or (unk is not None and i == unk) for i in ids):
        raise RuntimeError("the tokenizer did not register the action tokens")
    return ActionVocab(token_ids=torch.tensor(ids[:-1], dtype=torch.long), end_id=int(ids[-1]))


def resize_for_vocab(model: Any, n_tokens: int) -> None:
    """Grow the input/output embeddings to hold ``n_tokens`` ids (never shrink: the
    published checkpoints pad their matrices beyond the tokenizer)."""
    rows = model.get_input_embeddings().weight.shape[0]
    if n_tokens > rows:
        # New rows start at the mean of the old ones (transformers' mean_resizing), so the
        # first steps do not see huge logits for never-trained tokens.
        model.resize_token_embeddings(n_tokens, pad_to_multiple_of=64)
