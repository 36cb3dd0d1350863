"""The training sample stream, a pure function of (seed, step), and the target transform.

Exact resume needs the data a resumed run sees to be the data the uninterrupted run would
have seen. So nothing here keeps hidden state across steps:

- ``global_batch(step)`` is slice ``[step*B, (step+1)*B)`` of an endless stream made of one
  seeded permutation of the dataset per epoch;
- every item also gets its own seed from ``(seed, step, slot)`` and its epoch, and
  ``SeededItems`` runs the dataset's ``__getitem__`` under them (global RNGs seeded, and
  ``dataset.set_epoch(epoch)`` for datasets that derive their randomness from it), so the
  dataset's own randomness (which N context clips are drawn) repeats too, in any worker,
  with any number of workers, and differs from epoch to epoch;
- each process of a multi-GPU run takes an interleaved share of the same global batch, so
  the global batch does not depend on the number of processes.

``ActionTokenCollate`` turns each sample's raw action chunk into FAST token ids and pads
them into ``action_tokens`` [B, L] (``-100`` marks padding, which the loss ignores).
"""

from __future__ import annotations

import contextlib
import math
import random
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch

from icwm.geometry import actions_about_z

IGNORE_INDEX = -100
# Per-clip batch keys [B, N, ...] (FrozenFeatures adds the two *_features ones).
CONTEXT_KEYS = ("context_start", "context_actions", "context_end", "context_mask",
                "context_start_features", "context_end_features")  # fmt: skip


def epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch, 0x5EED]).permutation(n)


def global_batch(step: int, n: int, batch_size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Dataset indices [batch_size] of the global batch at ``step`` and each one's epoch
    [batch_size] (a batch may straddle two epochs)."""
    start = step * batch_size
    out, epochs, pos = [], [], start
    while pos < start + batch_size:
        e, offset = divmod(pos, n)
        take = min(n - offset, start + batch_size - pos)
        out.append(epoch_permutation(n, seed, e)[offset : offset + take])
        epochs.append(np.full(take, e, dtype=np.int64))
        pos += take
    return np.concatenate(out), np.concatenate(epochs)


def item_seeds(step: int, batch_size: int, seed: int) -> np.ndarray:
    """One 63-bit seed per slot of the global batch at ``step`` [batch_size]."""
    rng = np.random.default_rng([seed, step, 0x17E5])
    return rng.integers(0, 2**63 - 1, size=batch_size, dtype=np.int64)


class StepBatchSampler:
    """Yields, for steps ``start_step .. total_steps-1``, this process's share of the global
    batch as ``(dataset index, item seed, epoch)`` keys. Batch sampler for a DataLoader."""

    def __init__(
        self,
        n: int,
        batch_size: int,
        seed: int,
        start_step: int,
        total_steps: int,
        rank: int = 0,
        world_size: int = 1,
    ):
        if n < 1:
            raise ValueError("the training dataset is empty")
        if batch_size % world_size:
            raise ValueError(
                f"batch_size {batch_size} must be divisible by the number of processes "
                f"{world_size} (batch_size is the global batch)"
            )
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.start_step, self.total_steps = start_step, total_steps
        self.rank, self.world_size = rank, world_size

    def __len__(self) -> int:
        return max(0, self.total_steps - self.start_step)

    def __iter__(self) -> Iterator[list[tuple[int, int, int]]]:
        share = slice(self.rank, None, self.world_size)
        for step in range(self.start_step, self.total_steps):
            idx, epochs = global_batch(step, self.n, self.batch_size, self.seed)
            seeds = item_seeds(step, self.batch_size, self.seed)
            keys = zip(idx[share], seeds[share], epochs[share], strict=True)
            yield [(int(i), int(s), int(e)) for i, s, e in keys]


def _seed_all(seed: int) -> None:
    """Seed python's, numpy's (legacy global) and torch's CPU RNGs from ``seed``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002
    # Not torch.manual_seed: it also queues CUDA seeding and costs ~5 ms per call.
    torch.default_generator.manual_seed(seed)


@contextlib.contextmanager
def kept_rng_states():
    """Run a block, then put python's, numpy's and torch's global RNG states back as they
    were (so dropout in the main process is not disturbed)."""
    # The legacy global numpy RNG is exactly what is being managed here.
    py, th = random.getstate(), torch.get_rng_state()
    np_ = np.random.get_state()  # noqa: NPY002
    try:
        yield
    finally:
        random.setstate(py)
        np.random.set_state(np_)  # noqa: NPY002
        torch.set_rng_state(th)


class SeededItems(torch.utils.data.Dataset):
    """Wraps a dataset so that ``self[(index, seed, epoch)]`` is ``dataset[index]`` computed
    with the global RNGs seeded from ``seed`` and, if the dataset has ``set_epoch``, at
    ``epoch`` (DemoDataset draws its context clips from (its seed, epoch, index)). Setting
    the epoch per item, inside whichever worker runs it, keeps workers in step."""

    def __init__(self, dataset: Any):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int, int]) -> dict[str, Any]:
        with kept_rng_states():
            return self._item(key)

    def __getitems__(self, keys: list[tuple[int, int, int]]) -> list[dict[str, Any]]:
        """A batch (the DataLoader's fetcher calls this when it exists): each item as
        ``self[key]`` gives it, with the caller's RNG states saved and put back once per
        batch instead of once per item (numpy's get/set_state alone was ~100 us an item,
        12 s of a 1000-step training at batch 128)."""
        with kept_rng_states():
            return [self._item(key) for key in keys]

    def _item(self, key: tuple[int, int, int]) -> dict[str, Any]:
        """``dataset[index]`` at ``epoch`` with the global RNGs seeded from ``seed``."""
        index, seed, epoch = key
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        _seed_all(seed)
        return self.dataset[index]


def pad_token_ids(ids: Sequence[Sequence[int]], pad: int = IGNORE_INDEX) -> torch.Tensor:
    """Ragged token id lists -> [B, L] long, right-padded with ``pad``."""
    length = max((len(x) for x in ids), default=0)
    out = torch.full((len(ids), max(1, length)), pad, dtype=torch.long)
    for row, x in enumerate(ids):
        if len(x):
            out[row, : len(x)] = torch.as_tensor(list(x), dtype=torch.long)
    return out


class ActionTokenCollate:
    """samples -> ``collate(samples)`` plus ``action_tokens`` [B, L] from the tokenizer.

    Tokenising here (in the DataLoader workers) keeps the model free of the tokenizer: it
    only ever sees token ids. ``tokenizer.encode(chunk [T, D]) -> list[int]``.
    ``yaw_frame``: each chunk is tokenised in its camera's yaw frame, turned by minus the
    row's true azimuth (``camera_params`` [B, 4], which ``RayMapCollate`` adds), as a
    ``SmallBackboneConfig.action_frame="camera_yaw"`` model predicts it.
    """

    def __init__(
        self, collate: Callable[[list[dict]], dict], tokenizer: Any, yaw_frame: bool = False
    ):
        self.collate, self.tokenizer, self.yaw_frame = collate, tokenizer, yaw_frame

    def __call__(self, samples: list[dict[str, Any]]) -> dict[str, Any]:
        chunks = np.stack([np.asarray(s["actions"], dtype=np.float32) for s in samples])
        batch = self.collate(samples)
        if self.yaw_frame:
            if "camera_params" not in batch:
                raise ValueError(
                    "yaw_frame needs each row's camera: batch['camera_params'] [B, 4] "
                    "(icwm.train.batches.RayMapCollate adds it)"
                )
            azimuth = np.asarray(batch["camera_params"], dtype=np.float64)[:, 0]
            chunks = actions_about_z(chunks, -azimuth)
        if hasattr(self.tokenizer, "batch_encode"):  # vectorised (icwm.tokenizers)
            ids = self.tokenizer.batch_encode(chunks)
        else:
            ids = [self.tokenizer.encode(chunk) for chunk in chunks]
        if any(len(x) == 0 for x in ids):
            raise ValueError("the action tokenizer returned no tokens for a chunk")
        batch["action_tokens"] = pad_token_ids(ids)
        return batch


class SharedContextPool:
    """samples -> ``collate(samples)`` with the context clips shared within each view.

    A sample's context costs 2N images, which makes ICWM training ~6x slower per step than
    MV on this CPU (measured, N=5, 64 px). The clips of a batch's rows that share a view
    (``psi_key``) are interchangeable: any of them is a valid context for any row of that
    view. So the first ``per_view`` clips drawn for a view's rows become that view's pool,
    each pool clip is encoded once, and row j of the view reads pool clips (j + r) mod P,
    r < N (distinct clips, a different combination per row; no RNG, so an exact resume
    sees the same batch). The model gets ``context_start`` / ``context_actions`` /
    ``context_end`` / ``context_mask`` (and frozen features, ``context_*_features``) as one
    pool [1, P, ...] and ``context_index`` [B, N]
    into it (``SmallICWM.encode_context``). Across steps every clip is still drawn.
    """

    def __init__(self, collate: Callable[[list[dict]], dict], per_view: int):
        if per_view < 1:
            raise ValueError(f"per_view must be >= 1, got {per_view}")
        self.collate, self.per_view = collate, per_view

    def __call__(self, samples: list[dict[str, Any]]) -> dict[str, Any]:
        batch = self.collate(samples)
        n = batch["context_actions"].shape[1]
        if n == 0:
            return batch
        if self.per_view < n:
            raise ValueError(f"per_view={self.per_view} is below the {n} clips a row reads")
        pool_rows: list[tuple[int, int]] = []  # (row, clip) of every pool clip
        index = torch.empty(len(batch["psi_key"]), n, dtype=torch.long)
        for key in dict.fromkeys(batch["psi_key"]):
            rows = [b for b, k in enumerate(batch["psi_key"]) if k == key]
            clips = [(b, c) for b in rows for c in range(n)][: self.per_view]
            offset = len(pool_rows)
            pool_rows += clips
            for j, b in enumerate(rows):
                index[b] = offset + (j + torch.arange(n)) % len(clips)
        rows_t = torch.tensor([b for b, _ in pool_rows])
        clips_t = torch.tensor([c for _, c in pool_rows])
        for name in CONTEXT_KEYS:
            if name in batch:  # the *_features keys only with frozen features
                batch[name] = batch[name][rows_t, clips_t][None]
        batch["context_index"] = index
        return batch


class RayMapCollate:
    """samples -> ``collate(samples)`` plus ``ray_map`` [B, 6, S, S] float32: the Plücker
    ray map (``icwm.envs.raymap``) of each row's camera, looked up by its ``psi_key`` in
    ``psis`` (key -> SystemConfig), what an exp_ray model reads instead of camera words;
    and ``camera_params`` [B, 4] (azimuth, elevation, distance, fovy; radians / metres),
    a ray-estimating model's teacher input under ``ray_policy_input="noisy_camera"``."""

    def __init__(self, collate: Callable[[list[dict]], dict], psis: dict[str, Any], size: int):
        self.collate, self.psis, self.size = collate, dict(psis), int(size)

    def __call__(self, samples: list[dict[str, Any]]) -> dict[str, Any]:
        from icwm.envs.raymap import ray_map

        batch = self.collate(samples)
        missing = sorted({k for k in batch["psi_key"] if k not in self.psis})
        if missing:
            raise KeyError(f"no psi for views {missing}; known: {sorted(self.psis)}")
        cams = [self.psis[k].camera for k in batch["psi_key"]]
        batch["ray_map"] = torch.from_numpy(np.stack([ray_map(c, self.size) for c in cams]))
        batch["camera_params"] = torch.tensor(
            [[math.radians(c.azimuth_deg), math.radians(c.elevation_deg), c.distance,
              math.radians(c.fovy_deg)] for c in cams], dtype=torch.float32,
        )  # fmt: skip
        return batch
