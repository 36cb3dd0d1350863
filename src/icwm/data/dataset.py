"""Training samples: a query frame, its target action chunk and N context clips of the
same configuration psi (keys: ``icwm.types.SAMPLE_KEYS``).

One sample is indexed by (view, episode, step t). Its context is drawn by
``ClipSampler`` from the view's own pool (segments of all episodes rendered under that
view, or its recorded probe pool). The random draw uses ``default_rng([seed, epoch,
index])``, so a sample's content depends on (seed, index, epoch) only: identical in any
worker process and after a resume. Call ``set_epoch`` before each epoch (workers created
afterwards see it; with ``persistent_workers`` recreate the loader instead).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Literal

import numpy as np
import torch

from icwm.data.clips import ClipSampler, FrameRef, ProbeClips, SegmentClips
from icwm.data.frames import FrameReader
from icwm.data.store import DatasetError, EpisodeStore
from icwm.envs.psi import AZIMUTH_SPLITS, SystemConfig
from icwm.errors import UserError
from icwm.types import SAMPLE_KEYS, ClipPool, ObsMode

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Which frames make up a training set, and how each sample's context is drawn."""

    path: str
    # Views to train on: an azimuth split ("train", "heldout", "all"), "stored" (every view
    # in the dataset), a comma list of degrees ("30,60"), or a tuple of psi keys / degrees.
    views: str | tuple[str, ...] = "train"
    n_context: int = 5  # N clips per sample; 0 for the MV / EXP baselines
    clip_steps: int = 5  # k: frames between a clip's o_start and o_end (= probing clip length)
    chunk: int = 5  # T: length of the target action chunk
    obs_mode: ObsMode = "rgb"
    context_source: Literal["segments", "probes"] = "segments"
    probe_strategy: str = "random"  # which stored probe pools, when context_source="probes"
    # The single-view reference: MV trained on this one azimuth only (overrides ``views``).
    single_view: float | None = None
    # False-context ablation: context drawn from psi rotated by +180 degrees.
    false_context: bool = False
    in_memory: bool = False  # load every used view's frames into RAM once
    tasks: tuple[str, ...] | None = None  # restrict to these tasks (None: all)
    seed: int = 0


def stored_psis(store: EpisodeStore) -> dict[str, SystemConfig]:
    """psi of every view present in the dataset, by key."""
    psis: dict[str, SystemConfig] = {}
    for e in store.episode_ids():
        for k in store.view_keys(e):
            if k not in psis:
                psis[k] = SystemConfig.from_dict(store.view_meta(e, k)["psi"])
    return psis


def _same_az(a: float, b: float) -> bool:
    return abs((a - b + 180.0) % 360.0 - 180.0) < 1e-6


def resolve_views(
    spec: str | tuple[str, ...], psis: dict[str, SystemConfig], single_view: float | None = None
) -> list[str]:
    """The stored view keys a spec names (see ``DatasetConfig.views``)."""
    if single_view is not None:
        spec = (str(single_view),)
    if isinstance(spec, str):
        if spec == "stored":
            return sorted(psis)
        if spec in AZIMUTH_SPLITS:  # a split: those of its azimuths the dataset has
            split = AZIMUTH_SPLITS[spec]
            keys = [
                k for k, p in psis.items() if any(_same_az(p.camera.azimuth_deg, a) for a in split)
            ]
            if not keys:
                stored = sorted({p.camera.azimuth_deg for p in psis.values()})
                raise UserError(f"no stored view in split {spec!r} {split}; stored: {stored}")
            return sorted(keys)
        items = spec.split(",")
    else:
        items = list(spec)
    keys: list[str] = []
    for item in items:
        item = str(item).strip()
        if item in psis:
            keys.append(item)
            continue
        try:
            az = float(item)
        except ValueError:
            raise UserError(
                f"view {item!r}: not a stored psi key, a number of degrees, 'stored' or a "
                f"split ({', '.join(AZIMUTH_SPLITS)}); stored views: {sorted(psis)}"
            ) from None
        match = [k for k, p in psis.items() if _same_az(p.camera.azimuth_deg, az)]
        if not match:
            stored = sorted({p.camera.azimuth_deg for p in psis.values()})
            raise UserError(f"no stored view at azimuth {az:g}; stored azimuths: {stored}")
        keys.extend(match)
    return sorted(dict.fromkeys(keys))


class DemoDataset(torch.utils.data.Dataset):
    """Samples with exactly the keys of ``icwm.types.SAMPLE_KEYS`` (torch tensors + str)."""

    def __init__(self, cfg: DatasetConfig):
        for name in ("n_context", "clip_steps", "chunk"):
            if getattr(cfg, name) < (0 if name == "n_context" else 1):
                raise UserError(f"DatasetConfig.{name} must be positive, got {getattr(cfg, name)}")
        self.cfg = cfg
        self.epoch = 0
        store = EpisodeStore(cfg.path)
        episodes = store.episode_ids()
        if cfg.tasks is not None:
            tasks = {store.meta(e)["task"] for e in episodes}
            unknown = set(cfg.tasks) - tasks
            if unknown:
                raise UserError(
                    f"tasks {sorted(unknown)} not in the dataset; it has {sorted(tasks)}"
                )
            episodes = [e for e in episodes if store.meta(e)["task"] in cfg.tasks]
        if not episodes:
            raise DatasetError(f"{cfg.path}: no episodes to train on")
        self.psis = stored_psis(store)
        if not self.psis:
            raise DatasetError(f"{cfg.path}: no rendered views; run `icwm data render` first")
        self.view_keys = resolve_views(cfg.views, self.psis, cfg.single_view)
        self.instructions = {e: store.meta(e)["instruction"] for e in episodes}
        self.reader = FrameReader(store, cfg.obs_mode, episodes)
        self.episodes_by_view = {
            k: [e for e in episodes if store.has_view(e, k)] for k in self.psis
        }

        index = []  # rows (view index, episode index, t)
        self.episode_ids = episodes
        pos = {e: i for i, e in enumerate(episodes)}
        for v, k in enumerate(self.view_keys):
            for e in self.episodes_by_view[k]:
                n = self.reader.length(e)
                index.append(np.stack([np.full(n, v), np.full(n, pos[e]), np.arange(n)], 1))
        self.index = np.concatenate(index).astype(np.int64)  # [num_samples, 3]

        self.sampler = self._build_sampler(store) if cfg.n_context > 0 else None
        context_keys = set(self.view_keys)
        if self.sampler is not None:
            context_keys |= {self.sampler.pool_key(k, cfg.false_context) for k in self.view_keys}
        if cfg.in_memory:
            nbytes = self.reader.load_views(sorted(context_keys), episodes)
            log.info("in-memory dataset: %.1f MB of frames", nbytes / 1e6)

    def _build_sampler(self, store: EpisodeStore) -> ClipSampler:
        cfg = self.cfg
        # False context needs the pools of views that are not trained on (psi + 180).
        keys = sorted(self.psis) if cfg.false_context else self.view_keys
        sources: dict[str, Any] = {}
        for k in keys:
            if cfg.context_source == "probes":
                if k in store.probe_keys(cfg.probe_strategy):
                    sources[k] = ProbeClips(store.read_probes(cfg.probe_strategy, k, cfg.obs_mode))
                elif k in self.view_keys:
                    store.read_probes(
                        cfg.probe_strategy, k, cfg.obs_mode
                    )  # raises, naming what exists
            elif self.episodes_by_view[k]:
                psi = self.psis[k].to_dict()
                eps = self.episodes_by_view[k]
                sources[k] = SegmentClips(k, psi, self.reader, eps, cfg.clip_steps)
        return ClipSampler(sources)

    def probe_pools(self) -> dict[str, ClipPool]:
        """The recorded probe pools the sampler draws context from (in RAM), by view key."""
        sources = self.sampler.sources.values() if self.sampler else ()
        return {s.key: s.pool for s in sources if isinstance(s, ProbeClips)}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def _obs(self, x: np.ndarray) -> torch.Tensor:
        """[..., H, W, 3] uint8 -> [..., 3, H, W]; keypoints unchanged."""
        if self.cfg.obs_mode == "rgb":
            return torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, -3)))
        return torch.from_numpy(np.asarray(x, dtype=np.float32))

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.sample_frames(i)[0]

    def sample_frames(self, i: int) -> tuple[dict[str, Any], dict[str, list[FrameRef]]]:
        """Sample ``i`` and where its images live: {"query_obs": [its FrameRef],
        "context_start": [N FrameRefs], "context_end": [N]} (``icwm.data.clips.FrameRef``),
        so a transform can look frames up by index instead of by their pixels."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range [0, {len(self)})")
        cfg = self.cfg
        v, e, t = (int(x) for x in self.index[i])
        key, eid = self.view_keys[v], self.episode_ids[e]
        psi = self.psis[key]
        rng = np.random.default_rng([cfg.seed, self.epoch, i])
        if self.sampler is not None:
            source, idx = self.sampler.draw(key, cfg.n_context, rng, cfg.false_context)
            clips, (start_refs, end_refs) = source.take(idx), source.frames(idx)
            start, actions, end = clips.start_obs, clips.actions, clips.end_obs
        else:
            frame = self.reader.frame(eid, key, t)
            start = end = np.zeros((0, *frame.shape), frame.dtype)
            actions = np.zeros((0, cfg.clip_steps, 7), np.float32)
            start_refs, end_refs = [], []
        sample = {
            "query_obs": self._obs(self.reader.frame(eid, key, t)),
            "context_start": self._obs(start),
            "context_actions": torch.from_numpy(actions.astype(np.float32)),
            "context_end": self._obs(end),
            "context_mask": torch.ones(len(actions), dtype=torch.bool),
            "instruction": self.instructions[eid],
            "camera": torch.tensor([psi.camera.azimuth_deg, psi.camera.elevation_deg]).float(),
            "proprio": torch.from_numpy(self.reader.proprio[eid][t].astype(np.float32)),
            "actions": torch.from_numpy(self.reader.action_chunk(eid, t, cfg.chunk)),
            "psi_key": key,
        }
        assert sample.keys() == SAMPLE_KEYS.keys()
        refs = {"query_obs": [((eid, key), t)], "context_start": start_refs,
                "context_end": end_refs}  # fmt: skip
        return sample, refs


class TransformedDataset(torch.utils.data.Dataset):
    """``dataset[i]`` passed through ``transform(sample) -> sample`` (e.g. one that adds
    keys, as ``icwm.train.features.FrozenFeatures``); epochs are forwarded."""

    def __init__(self, dataset: Any, transform: Any):
        self.dataset, self.transform = dataset, transform

    def set_epoch(self, epoch: int) -> None:
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.transform(self.dataset[i])


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors along a new leading B; strings become lists."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    out: dict[str, Any] = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out
