"""Frozen image-encoder features, computed once, as a transform that adds its own keys.

A frozen conv stem (``SmallBackboneConfig.freeze_image_encoder``) maps a frame to the same
features every step, so training need not run it 2N+1 times per sample and step.
``FrozenFeatures`` encodes every frame a dataset holds in RAM (and its probe pools) once,
then, applied to a sample, adds the keys of ``FEATURE_KEYS`` next to the images; the model
reads those keys where present (``SmallICWM``: an explicit key, not a guess from the
tensor's dtype or shape). The dataset's frames are left as they are.

Training looks features up by where each frame lives (``DemoDataset.sample_frames``:
(episode, view, t) or (probe pool, t)), never by hashing its pixels: ``FeaturedDataset``.
Applied to a bare sample (no frame index), the transform falls back to a checksum of each
image's bytes (``frame_key``; ~4x the index lookup's cost at 64 px, N=5:
benchmarks/bench_frozen_features.py); both give the same features (identical frames,
e.g. a probe's end and the next one's start, share one row). What was computed for a
(dataset, encoder weights) pair is kept in ``FROZEN_FEATURES``, a named cache bounded to
a few pairs: the pipeline trains mv, exp and icwm on one dataset with one encoder and
encodes its frames once.
"""

from __future__ import annotations

import hashlib
import zlib
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icwm.data.clips import FrameRef, probe_group
from icwm.data.dataset import TransformedDataset

# Keys FrozenFeatures adds to a sample (F: the frozen encoder's feature size).
FEATURE_KEYS: dict[str, str] = {
    "query_features": "[F] float32: the frozen encoder's features of query_obs",
    "context_start_features": "[N, F] float32: ... of context_start",
    "context_end_features": "[N, F] float32: ... of context_end",
}
_OF = {"query_features": "query_obs", "context_start_features": "context_start",
       "context_end_features": "context_end"}  # fmt: skip


class FeatureCache:
    """A named LRU cache: key -> {(episode id, view key): features [L, F]}, holding at most
    ``max_entries`` keys (the least recently used is dropped first)."""

    def __init__(self, name: str, max_entries: int):
        if max_entries < 1:
            raise ValueError(f"FeatureCache {name!r}: max_entries must be >= 1")
        self.name, self.max_entries = name, max_entries
        self._entries: OrderedDict[tuple, dict] = OrderedDict()

    def entry(self, key: tuple) -> dict:
        """The (mutable) features stored under ``key``; a new empty one if there is none."""
        if key in self._entries:
            self._entries.move_to_end(key)
        else:
            self._entries[key] = {}
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
        return self._entries[key]

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: tuple) -> bool:
        return key in self._entries

    def clear(self) -> None:
        self._entries.clear()

    def __repr__(self) -> str:
        return f"FeatureCache({self.name!r}, {len(self)}/{self.max_entries} entries)"


FROZEN_FEATURES = FeatureCache("frozen-encoder-features", max_entries=4)


def module_fingerprint(module: torch.nn.Module) -> str:
    """A hash of a module's parameters and buffers (names, shapes, dtypes, values)."""
    h = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}{tuple(t.shape)}{t.dtype}".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def frame_key(chw: np.ndarray) -> int:
    """The lookup key of one image [3, H, W] uint8 (as a sample carries it): CRC-32 and
    Adler-32 of its bytes as one 64-bit int (half the cost of blake2b here; ``compute``
    checks that no two different frames of the dataset share one)."""
    data = np.ascontiguousarray(chw).data
    return zlib.crc32(data) << 32 | zlib.adler32(data)


class FrozenFeatures:
    """sample -> the sample plus ``FEATURE_KEYS`` (images stay): the features of each of its
    images, looked up by frame index (``indexed``) or by the image's bytes (``__call__``).
    Build it with ``compute``."""

    def __init__(self, index: dict[int, int], features: np.ndarray, rows: dict[tuple, np.ndarray]):
        self.index, self.features = index, features  # features [M, F] float32
        self.rows = rows  # FrameRef group -> the feature row of each of its frames [L] int64

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    @classmethod
    def compute(
        cls,
        dataset: Any,
        encode: Callable[[np.ndarray], np.ndarray],
        cache_key: tuple,
        cache: FeatureCache = FROZEN_FEATURES,
    ) -> FrozenFeatures:
        """Encode the in-RAM frames of ``dataset`` (a DemoDataset with ``in_memory``) and its
        probe pools. ``encode(frames [L, H, W, 3] uint8) -> [L, F] float32``; one call over
        every view not yet in ``cache[cache_key]`` (so it can batch across views), one per
        probe pool's start and end frames not yet there (an icwm training's pools cost ~100
        s to encode on one thread, 1.5x its 1000 steps: measured on runs/sci-nc)."""
        if not dataset.cfg.in_memory:
            raise ValueError("frozen features need DatasetConfig.in_memory=True (views in RAM)")
        if dataset.cfg.obs_mode != "rgb":
            raise ValueError("frozen features encode images: DatasetConfig.obs_mode='rgb' only")
        frames = dataset.reader.loaded_views()
        memo = cache.entry(cache_key)
        pairs = [p for p in frames if p not in memo]
        if pairs:
            lengths = [len(frames[p]) for p in pairs]
            out = encode(np.concatenate([frames[p] for p in pairs]))
            memo.update(zip(pairs, np.split(out, np.cumsum(lengths)[:-1]), strict=True))
        # (FrameRef group, its images [L, H, W, 3], their features [L, F])
        parts = [(p, frames[p], memo[p]) for p in frames]
        strategy = dataset.cfg.probe_strategy
        for key, pool in dataset.probe_pools().items():
            for end, images in (("start", pool.start_obs), ("end", pool.end_obs)):
                slot = ("probe pool", strategy, key, end)  # never a (episode, view) pair
                if slot not in memo:
                    memo[slot] = encode(images)
                parts.append((probe_group(key, end), images, memo[slot]))
        index: dict[int, int] = {}
        first: dict[int, tuple[np.ndarray, int]] = {}  # key -> (images, t) of its first frame
        rows: list[np.ndarray] = []
        group_rows: dict[tuple, np.ndarray] = {}
        for group, images, feats in parts:
            chw = np.ascontiguousarray(np.moveaxis(images, -1, -3))
            at = np.empty(len(chw), np.int64)
            for t in range(len(chw)):
                key = frame_key(chw[t])
                if key not in index:
                    index[key], first[key] = len(rows), (images, t)
                    rows.append(feats[t])
                elif not np.array_equal(first[key][0][first[key][1]], images[t]):
                    raise ValueError("frozen features: two different frames share a key")
                # else: the same image twice (a probe's end is the next one's start): one row
                at[t] = index[key]
            group_rows[group] = at
        if not rows:
            raise ValueError("frozen features: the dataset holds no frames in RAM")
        return cls(index, np.stack(rows).astype(np.float32, copy=False), group_rows)

    def _features(self, rows: list[int], shape: tuple[int, ...]) -> torch.Tensor:
        out = self.features[np.asarray(rows, dtype=np.int64)]
        return torch.from_numpy(out.reshape(*shape, self.feature_dim))

    def lookup(self, images: torch.Tensor, what: str) -> torch.Tensor:
        """images [..., 3, H, W] uint8 -> their features [..., F]."""
        flat = images.reshape(-1, *images.shape[-3:]).numpy()
        rows = []
        for img in flat:
            row = self.index.get(frame_key(img))
            if row is None:
                raise KeyError(
                    f"{what}: an image without precomputed features (not among the dataset's "
                    "frames in RAM or its probe pools when FrozenFeatures.compute ran)"
                )
            rows.append(row)
        return self._features(rows, tuple(images.shape[:-3]))

    def lookup_frames(
        self, refs: list[FrameRef], shape: tuple[int, ...], what: str
    ) -> torch.Tensor:
        """The features [*shape, F] of the frames at ``refs`` (``icwm.data.clips.FrameRef``)."""
        try:
            rows = [int(self.rows[group][t]) for group, t in refs]
        except (KeyError, IndexError):
            raise KeyError(
                f"{what}: a frame without precomputed features (not among the dataset's "
                "frames in RAM or its probe pools when FrozenFeatures.compute ran)"
            ) from None
        return self._features(rows, shape)

    def indexed(self, sample: dict[str, Any], frames: dict[str, list[FrameRef]]) -> dict[str, Any]:
        """``sample`` plus ``FEATURE_KEYS``, looked up by ``frames`` (where each of its images
        lives: ``DemoDataset.sample_frames``); no image is read or hashed."""
        out = dict(sample)
        for key, of in _OF.items():
            out[key] = self.lookup_frames(frames[of], tuple(sample[of].shape[:-3]), of)
        return out

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        """``sample`` plus ``FEATURE_KEYS``, looked up by each image's bytes (for a sample
        that carries no frame index; ``FeaturedDataset`` does not hash)."""
        out = dict(sample)
        for key, of in _OF.items():
            out[key] = self.lookup(sample[of], of)
        return out


class FeaturedDataset(TransformedDataset):
    """A DemoDataset's samples plus ``FrozenFeatures``' keys, looked up by frame index
    (``DemoDataset.sample_frames``): the training path, which never hashes pixels."""

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.transform.indexed(*self.dataset.sample_frames(i))


def features_cache_key(data_path: str, encoder: torch.nn.Module) -> tuple[str, str]:
    """(resolved dataset path, fingerprint of the encoder's weights)."""
    return (str(Path(data_path).resolve()), module_fingerprint(encoder))
