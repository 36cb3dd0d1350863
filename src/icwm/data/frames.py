"""Random access to single frames and action slices of a store, for samplers and datasets.

Zarr arrays are opened lazily and kept open per process; the cache is dropped when the
reader is pickled (DataLoader workers with 'spawn' re-open their own). ``load_views``
reads whole views into RAM for when per-frame file reads are the bottleneck.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from tqdm import tqdm

from icwm.data.store import EpisodeStore


class FrameReader:
    """frame(episode_id, key, t) -> [H,W,3] uint8 or [K,2] float32; actions per episode."""

    def __init__(self, store: EpisodeStore, obs_mode: str, episode_ids: list[str]):
        self.store = store
        self.obs_mode = obs_mode
        # Actions and proprio are small: keep every episode's in RAM from the start.
        self.actions = {e: store.read_actions(e) for e in episode_ids}
        self.proprio = {e: store.read_proprio(e) for e in episode_ids}
        self._open: dict[tuple[str, str], Any] = {}
        self._ram: dict[tuple[str, str], np.ndarray] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_open"] = {}
        return state

    def load_views(self, keys: list[str], episode_ids: list[str]) -> int:
        """Read every frame of these views into RAM; returns the bytes held."""
        pairs = [(e, k) for k in keys for e in episode_ids if self.store.has_view(e, k)]
        for e, k in tqdm(pairs, desc="load views", unit="ep", leave=False):
            self._ram[(e, k)] = self.store.view_array(e, k, self.obs_mode)[...]
        return sum(a.nbytes for a in self._ram.values())

    def _array(self, episode_id: str, key: str) -> Any:
        arr = self._ram.get((episode_id, key))
        if arr is None:
            arr = self._open.get((episode_id, key))
            if arr is None:
                arr = self.store.view_array(episode_id, key, self.obs_mode)
                self._open[(episode_id, key)] = arr
        return arr

    def frame(self, episode_id: str, key: str, t: int) -> np.ndarray:
        return np.asarray(self._array(episode_id, key)[int(t)])

    def length(self, episode_id: str) -> int:
        return len(self.actions[episode_id])

    def action_chunk(self, episode_id: str, t: int, n: int) -> np.ndarray:
        """actions[t : t+n] [n, 7], padded past the episode end by repeating the last one."""
        a = self.actions[episode_id]
        idx = np.minimum(np.arange(t, t + n), len(a) - 1)
        return a[idx]
