"""Random access to single frames and action slices of a store, for samplers and datasets.

Arrays are opened lazily and kept open per process; the cache is dropped when the reader
is pickled (DataLoader workers with 'spawn' re-open their own). A frame is one chunk
file: ``FrameFile`` reads and zstd-decodes it directly (~0.2 ms), because zarr's
general read path costs ~1-4 ms per call here (its async event-loop round trip), which
made the loader the bottleneck. It only does so for the layout ``store`` writes
(bytes + zstd codecs, one chunk per frame, '/' keys) and falls back to zarr otherwise.
``load_views`` reads whole views into RAM for when even that is too slow.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from tqdm import tqdm

from icwm.data.store import OBS_ARRAYS, DatasetError, EpisodeStore


class FrameFile:
    """frames[t] of a frame-chunked zarr array, one chunk-file read + zstd decode each."""

    def __init__(self, path, arr: Any):
        import numcodecs

        self.path, self.shape, self.dtype = path, tuple(arr.shape), arr.dtype
        self._zstd = numcodecs.Zstd()
        self._tail = "/".join(["0"] * (len(self.shape) - 1))

    @staticmethod
    def supports(arr: Any) -> bool:
        meta = arr.metadata.to_dict()
        codecs = [c["name"] for c in meta.get("codecs", [])]
        little = arr.dtype.itemsize == 1 or arr.dtype.byteorder in ("<", "=", "|")
        sep = meta.get("chunk_key_encoding", {}).get("configuration", {}).get("separator")
        return (
            codecs == ["bytes", "zstd"]
            and little
            and sep == "/"
            and tuple(arr.chunks) == (1, *arr.shape[1:])
        )

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, t: int) -> np.ndarray:
        if not 0 <= t < self.shape[0]:
            raise IndexError(f"frame {t} out of range [0, {self.shape[0]}) in {self.path}")
        f = self.path / "c" / f"{t}/{self._tail}"
        try:
            raw = self._zstd.decode(f.read_bytes())
        except FileNotFoundError:
            raise DatasetError(f"{self.path}: frame {t} is missing (truncated chunk)") from None
        except Exception as e:
            raise DatasetError(f"{self.path}: frame {t} chunk is corrupted ({e})") from None
        return np.frombuffer(raw, self.dtype).reshape(self.shape[1:])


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
            arr = self._array(e, k)  # FrameFile where it can: zarr's [...] was ~8 ms a view
            is_file = isinstance(arr, FrameFile)
            self._ram[(e, k)] = np.stack([arr[t] for t in range(len(arr))]) if is_file else arr[...]
            self._open.pop((e, k), None)
        return sum(a.nbytes for a in self._ram.values())

    def loaded_views(self) -> dict[tuple[str, str], np.ndarray]:
        """The views ``load_views`` holds in RAM: {(episode id, view key): [L, ...obs]}
        (a new dict of the same arrays; do not write to them)."""
        return dict(self._ram)

    def _array(self, episode_id: str, key: str) -> Any:
        arr = self._ram.get((episode_id, key))
        if arr is None:
            arr = self._open.get((episode_id, key))
            if arr is None:
                arr = self.store.view_array(episode_id, key, self.obs_mode)
                if FrameFile.supports(arr):
                    # the array's own directory: a 1-frame keypoints array also has
                    # frame-sized chunks (reading "images" there was a bug)
                    name = OBS_ARRAYS[self.obs_mode]
                    arr = FrameFile(self.store.view_dir(episode_id, key) / name, arr)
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
