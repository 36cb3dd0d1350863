"""Observations whose camera images are rendered only when read.

Rendering dominates a control step on a CPU (LIBERO: ~90 ms a frame under llvmpipe vs
~10 ms of physics; the tabletop: ~5.5 ms a 64 px frame vs well under 1 ms), yet an
evaluation reads the observation only when it replans (once per executed chunk) and
probing only at a clip's two ends. ``LazyObs`` holds the cheap
entries (proprio, keypoints) and renders an image on first access; reading it after the
env has moved on (another step, reset or set_state) raises instead of silently showing
the wrong state. ``materialize`` turns one into a plain dict (renders what is left).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np


class LazyObs(Mapping):
    """Mapping ``key -> array``; ``lazy[key]()`` renders that image for the current state.

    ``version()`` is the env's state counter, read at creation and again on access."""

    def __init__(
        self,
        eager: dict[str, np.ndarray],
        lazy: dict[str, Callable[[], np.ndarray]],
        version: Callable[[], int],
    ) -> None:
        self._data, self._lazy, self._version_fn = dict(eager), dict(lazy), version
        self._version = version()
        self._order = [*lazy, *(k for k in eager if k not in lazy)]
        self._lazy_keys = tuple(lazy)

    def __getitem__(self, key: str) -> np.ndarray:
        if key in self._data:
            return self._data[key]
        if key not in self._lazy:
            raise KeyError(key)
        if self._version_fn() != self._version:
            raise RuntimeError(
                f"observation {key!r} read after the env moved on (rendered lazily): read "
                "it before the next step/reset/set_state, or call materialize(obs) first"
            )
        self._data[key] = self._lazy.pop(key)()
        return self._data[key]

    def __contains__(self, key: object) -> bool:  # Mapping's default would render it
        return key in self._data or key in self._lazy

    def __iter__(self) -> Iterator[str]:
        return iter(self._order)

    def __len__(self) -> int:
        return len(self._order)

    def rendered(self) -> tuple[str, ...]:
        """The image keys rendered so far."""
        return tuple(k for k in self._lazy_keys if k in self._data)


def materialize(obs: Any) -> Any:
    """A plain dict of ``obs`` (a LazyObs renders its remaining images now); other
    observations are returned as they are."""
    if isinstance(obs, LazyObs):
        return {k: obs[k] for k in obs}
    return obs
