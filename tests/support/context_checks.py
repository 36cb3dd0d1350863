"""Checks shared by the tests of context readers (calibration token, in-context Jacobian):
a model's answer from a selection of an encoded pool equals its answer from those clips
given directly, and N = 0 clips is a valid context."""

from __future__ import annotations

from typing import Any

import torch


def only_clips(batch: dict[str, Any], index: list[int] | slice) -> dict[str, Any]:
    """``batch`` with its context_* tensors cut to the clips at ``index`` (dim 1)."""
    return {
        k: (torch.as_tensor(v)[:, index] if k.startswith("context_") else v)
        for k, v in batch.items()
    }


def assert_pool_selection_equals_direct(model, batch: dict[str, Any], index: list[int]) -> None:
    """Encoding the batch's clips once and selecting ``index`` gives the logits and greedy
    ids of the model given just those clips (a batch-1 ``batch``)."""
    picked = model.encode_context(batch).select(torch.tensor([index]))
    direct = only_clips(batch, index)
    torch.testing.assert_close(model(batch, picked)[0], model(direct)[0], rtol=1e-5, atol=1e-5)
    assert model.generate(batch, picked) == model.generate(direct)
