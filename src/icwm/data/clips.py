"""Interaction clips ``(o_start, a_1..a_k, o_end)`` and the per-configuration sampler.

Two sources, both indexed by ``SystemConfig.key``:

- **segments** of training trajectories: ``(o_t, a_t..a_{t+k-1}, o_{t+k})`` within one
  episode and one view, for every ``t`` with ``t + k < L`` (k = 5 by default, the probing
  clip length, so training and test clips look alike);
- **probes**: task-agnostic random motions recorded under the configuration by
  ``icwm.envs.probing.run_probe`` (``icwm data probe``), stored under the view.

``ClipSampler`` draws the N clips of one sample from the pool of the sample's own
configuration, across all of its episodes, and never from another configuration, except
on purpose for the false-context ablation (psi rotated by +180 degrees; if the dataset
has no pool at exactly that key, the nearest azimuth with every other parameter equal,
which it states once).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from icwm.data.frames import FrameReader
from icwm.envs.psi import SystemConfig
from icwm.types import ClipPool

log = logging.getLogger(__name__)

# Where a frame lives in a dataset: (group, t) with group (episode id, view key) for frame
# t of a rendered view, probe_group(view key, "start" | "end") for clip t of a probe pool.
FrameRef = tuple[tuple[str, ...], int]


def probe_group(key: str, end: str) -> tuple[str, str, str]:
    """The FrameRef group of a probe pool's start or end frames (``end``: start | end)."""
    return ("probes", key, end)


class ClipSource(Protocol):
    """Clips of one configuration, read on demand."""

    psi: dict[str, Any]

    def __len__(self) -> int: ...

    def take(self, idx: np.ndarray) -> ClipPool:
        """The clips at ``idx`` (int [n]) as a ClipPool."""

    def frames(self, idx: np.ndarray) -> tuple[list[FrameRef], list[FrameRef]]:
        """Where the start and end frames of the clips at ``idx`` live (``take``'s order)."""


@dataclasses.dataclass
class SegmentClips:
    """Every k-step segment of every episode rendered under one view (lazy frames)."""

    key: str
    psi: dict[str, Any]
    reader: FrameReader
    episode_ids: list[str]
    clip_steps: int = 5

    def __post_init__(self) -> None:
        if self.clip_steps < 1:
            raise ValueError(f"clip_steps must be >= 1, got {self.clip_steps}")
        eps, starts = [], []
        for i, e in enumerate(self.episode_ids):
            n = self.reader.length(e) - self.clip_steps  # start t needs frame t+k < L
            if n > 0:
                eps.append(np.full(n, i, dtype=np.int32))
                starts.append(np.arange(n, dtype=np.int32))
        if not eps:
            raise ValueError(
                f"view {self.key}: no episode is longer than clip_steps={self.clip_steps}"
            )
        self.clip_episode = np.concatenate(eps)  # [M] index into episode_ids
        self.clip_start = np.concatenate(starts)  # [M] t

    def __len__(self) -> int:
        return len(self.clip_start)

    def frames(self, idx: np.ndarray) -> tuple[list[FrameRef], list[FrameRef]]:
        ids, starts = self.episode_ids, self.clip_start
        refs = [((ids[self.clip_episode[i]], self.key), int(starts[i])) for i in np.asarray(idx)]
        return refs, [(group, t + self.clip_steps) for group, t in refs]

    def take(self, idx: np.ndarray) -> ClipPool:
        k, starts, ends, acts = self.clip_steps, [], [], []
        for i in np.asarray(idx):
            e, t = self.episode_ids[self.clip_episode[i]], int(self.clip_start[i])
            starts.append(self.reader.frame(e, self.key, t))
            ends.append(self.reader.frame(e, self.key, t + k))
            acts.append(self.reader.actions[e][t : t + k])
        if not starts:  # N = 0: empty arrays that still have the frame's shape
            frame = self.reader.frame(self.episode_ids[0], self.key, 0)
            starts = ends = np.zeros((0, *frame.shape), frame.dtype)
            return ClipPool(starts, np.zeros((0, k, 7), np.float32), ends.copy(), self.psi)
        return ClipPool(
            np.stack(starts), np.stack(acts).astype(np.float32), np.stack(ends), self.psi
        )


@dataclasses.dataclass
class ProbeClips:
    """A recorded probe pool (already in RAM; pools are small)."""

    pool: ClipPool

    def __post_init__(self) -> None:
        self.key = SystemConfig.from_dict(self.pool.psi).key

    @property
    def psi(self) -> dict[str, Any]:
        return self.pool.psi

    def __len__(self) -> int:
        return len(self.pool)

    def frames(self, idx: np.ndarray) -> tuple[list[FrameRef], list[FrameRef]]:
        rows = [int(i) for i in np.asarray(idx)]
        start, end = probe_group(self.key, "start"), probe_group(self.key, "end")
        return [(start, t) for t in rows], [(end, t) for t in rows]

    def take(self, idx: np.ndarray) -> ClipPool:
        idx = np.asarray(idx, dtype=np.int64)
        p = self.pool
        return ClipPool(p.start_obs[idx], p.actions[idx], p.end_obs[idx], p.psi)


def _circular_gap(a: float, b: float) -> float:
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def false_context_key(key: str, psis: Mapping[str, SystemConfig]) -> tuple[str, str]:
    """The pool used as false context for ``key``: psi rotated by +180 deg, or the nearest
    stored azimuth with every other parameter equal. Returns (key, how it was chosen)."""
    target = psis[key].rotated(180.0)
    if target.key in psis:
        return target.key, f"{key} -> {target.key} (psi + 180 deg)"
    same_rest = [k for k, p in psis.items() if p.with_azimuth(target.camera.azimuth_deg) == target]
    if not same_rest:
        raise ValueError(
            f"false context for {key}: no pool shares its elevation, distance, fov and "
            f"morphology; pools: {sorted(psis)}"
        )
    best = min(
        same_rest,
        key=lambda k: (_circular_gap(psis[k].camera.azimuth_deg, target.camera.azimuth_deg), k),
    )
    az, want = psis[best].camera.azimuth_deg, target.camera.azimuth_deg
    return best, f"{key} -> {best} (no pool at azimuth {want:g}; nearest is {az:g})"


class ClipSampler:
    """Draw N clips for a sample from its own configuration's pool (or, for the
    false-context ablation, from the pool of psi + 180 degrees)."""

    def __init__(self, sources: Mapping[str, ClipSource]):
        if not sources:
            raise ValueError("ClipSampler needs at least one clip pool")
        self.sources = dict(sources)
        self.psis = {k: SystemConfig.from_dict(s.psi) for k, s in self.sources.items()}
        for k, p in self.psis.items():
            if p.key != k:
                raise ValueError(f"pool stored under {k} holds psi {p.key}")
        self._false: dict[str, str] = {}

    def pool_key(self, key: str, false_context: bool = False) -> str:
        if key not in self.sources:
            raise KeyError(f"no clip pool for configuration {key}; pools: {sorted(self.sources)}")
        if not false_context:
            return key
        if key not in self._false:
            self._false[key], how = false_context_key(key, self.psis)
            log.warning("false context: %s", how)
        return self._false[key]

    def draw(
        self, key: str, n: int, rng: np.random.Generator, false_context: bool = False
    ) -> tuple[ClipSource, np.ndarray]:
        """The pool and the indices (int [n]) of n clips (without replacement unless the
        pool is smaller than n): ``source.take(idx)`` reads them, ``source.frames(idx)``
        says where their frames live."""
        source = self.sources[self.pool_key(key, false_context)]
        m = len(source)
        return source, rng.choice(m, size=n, replace=m < n) if n else np.zeros(0, np.int64)

    def sample(
        self, key: str, n: int, rng: np.random.Generator, false_context: bool = False
    ) -> ClipPool:
        """n clips (without replacement unless the pool is smaller than n)."""
        source, idx = self.draw(key, n, rng, false_context)
        return source.take(idx)
