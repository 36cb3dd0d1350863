"""The policy interface every evaluator, server and client talks to."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from icwm.types import ClipPool


class Policy(Protocol):
    """A closed-loop policy. ``predict_action`` returns an action chunk ``[T, 7]``."""

    def reset(self) -> None:
        """Forget per-episode state (held context samples, caches)."""

    def set_context(self, pool: ClipPool | None) -> None:
        """Install the probe pool of the current configuration (None: no context)."""

    def predict_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """obs: the env's observation dict ("image" [H, W, 3] uint8 or "keypoints" [K, 2],
        "proprio" [P]) -> actions [T, 7] in [-1, 1]."""

    def metadata(self) -> dict[str, Any]:
        """What a server announces: variant, context size, obs mode and shape, chunk size."""
