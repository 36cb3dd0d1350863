"""Context ablations, applied to a batch at evaluation time (no retraining).

- ``none``: the batch as it is.
- ``no_actions``: clip actions zeroed; the images stay.
- ``no_images``: clip start/end observations blanked (all zeros: a black image in rgb
  mode, every keypoint at the image centre in keypoints mode); the actions stay.
- ``no_context``: the clips removed (N = 0); the model sees only the query.
- ``false_context``: clips from the configuration 180 degrees away (``psi.rotated(180)``).
  That is data-side: only the caller has that pool, so it passes the replacement clips as
  ``false_clips`` (a dict with ``context_start``, ``context_actions``, ``context_end`` and
  optionally ``context_mask``), e.g. sampled from the clip pool of ``psi.rotated(180)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from icwm.types import ABLATIONS, Ablation

CONTEXT_KEYS = ("context_start", "context_actions", "context_end", "context_mask")


def _zeros_like(x: Any) -> Any:
    return torch.zeros_like(x) if isinstance(x, torch.Tensor) else np.zeros_like(x)


def _no_clips(x: Any) -> Any:
    return x[:, :0]


def apply_context_ablation(
    batch: dict[str, Any], name: Ablation, false_clips: dict[str, Any] | None = None
) -> dict[str, Any]:
    """A shallow copy of ``batch`` with its context ablated as ``name`` says."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown context ablation {name!r}; valid: {', '.join(ABLATIONS)}")
    out = dict(batch)
    if name == "none":
        return out
    if name == "false_context":
        if false_clips is None:
            raise ValueError(
                "false_context needs false_clips: the clips of the configuration 180 degrees "
                "away (psi.rotated(180)), which only the data side can supply"
            )
        missing = [k for k in CONTEXT_KEYS[:3] if k not in false_clips]
        if missing:
            raise ValueError(f"false_clips lacks {missing}; it needs {list(CONTEXT_KEYS[:3])}")
        out.update({k: false_clips[k] for k in CONTEXT_KEYS if k in false_clips})
        if "context_mask" not in false_clips:
            out.pop("context_mask", None)
        return out
    missing = [k for k in CONTEXT_KEYS[:3] if k not in batch]
    if missing:
        raise ValueError(f"ablation {name!r} needs context in the batch; it lacks {missing}")
    if name == "no_actions":
        out["context_actions"] = _zeros_like(batch["context_actions"])
    elif name == "no_images":
        out["context_start"] = _zeros_like(batch["context_start"])
        out["context_end"] = _zeros_like(batch["context_end"])
    elif name == "no_context":
        for key in CONTEXT_KEYS:
            if key in batch:
                out[key] = _no_clips(batch[key])
    return out
