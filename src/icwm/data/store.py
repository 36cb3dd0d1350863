"""The on-disk dataset: one directory per episode, one zarr v3 array per field.

Layout (``SCHEMA.md`` in every dataset root says the same)::

    root/
      icwm_dataset.json                 format name + version (+ free-form creator info)
      SCHEMA.md                         this layout, for humans
      episodes/<episode_id>/
        meta.json                       task, instruction, success, seed, length, source
        states/  actions/  proprio/  kept_index/     zarr arrays [L,S] [L,7] [L,8] [L]
        views/<psi.key>/
          meta.json                     psi (SystemConfig.to_dict()), obs modes, shapes
          images/                       uint8 [L,H,W,3], one chunk per frame
          keypoints/                    float32 [L,K,2], one chunk
      probes/<strategy>/<psi.key>/
        meta.json                       psi, strategy, modes, clip_steps
        actions/                        [M,k,7]
        start_images/ end_images/       [M,H,W,3] (and/or start_keypoints/ end_keypoints/)
      rejected/<episode_id>.json        failed expert runs (so a resumed collect skips them)

Why a directory of small zarr arrays rather than one big array per field: (1) atomicity
is a rename - an episode (or one view of it) is written into ``.tmp-*`` and renamed into
place, so a reader never sees half of one and an interrupted job resumes by skipping
what exists; (2) rendering adds views to episodes long after ``collect``, from several
processes at once, without rewriting anything; (3) a training sample needs a few single
frames from many episodes of one view, and with one zstd chunk per frame each is one
small file read (about 1 ms here; ``DatasetConfig.in_memory`` removes even that).
Chunks carry a zstd checksum so bit rot fails loudly; zarr silently fills a *missing*
chunk with zeros, so ``validate`` checks every chunk file exists.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from icwm.errors import UserError
from icwm.io import temp_beside, write_json_atomic

FORMAT_NAME = "icwm-episodes"
FORMAT_VERSION = 1
MANIFEST = "icwm_dataset.json"
TMP_PREFIX = ".tmp-"
_write_json = functools.partial(write_json_atomic, prefix=TMP_PREFIX)
OBS_ARRAYS = {"rgb": "images", "keypoints": "keypoints"}

SCHEMA_MD = f"""# {FORMAT_NAME} v{FORMAT_VERSION}

episodes/<episode_id>/meta.json: task, instruction, success, seed, length L, source
episodes/<episode_id>/states      float64 [L, S]  simulator state before action t
episodes/<episode_id>/actions     float32 [L, 7]  (dx, dy, dz, droll, dpitch, dyaw, gripper)
episodes/<episode_id>/proprio     float32 [L, 8]  end-effector pose and gripper before step t
episodes/<episode_id>/kept_index  int32   [L]     step index in the raw run (after cleaning)
episodes/<episode_id>/views/<psi_key>/meta.json: psi (SystemConfig dict), modes
episodes/<episode_id>/views/<psi_key>/images     uint8   [L, H, W, 3]  render of states[t]
episodes/<episode_id>/views/<psi_key>/keypoints  float32 [L, K, 2]     in [-1, 1]
probes/<strategy>/<psi_key>/{{actions [M, k, 7], start_images, end_images [M, H, W, 3],
    start_keypoints, end_keypoints [M, K, 2]}} + meta.json (psi, modes)
rejected/<episode_id>.json: expert runs that failed (kept out of the dataset)

Arrays are zarr v3, zstd with checksum; images one chunk per frame. Every episode and
every view is written to a .tmp-* directory and renamed into place (atomic).
"""


class DatasetError(UserError):
    """A dataset on disk is missing, malformed or corrupted; the message names where."""


@dataclasses.dataclass
class Episode:
    """One demonstration. states [L,S] float64, actions [L,7], proprio [L,8]."""

    episode_id: str
    states: np.ndarray
    actions: np.ndarray
    proprio: np.ndarray
    task: str
    instruction: str
    success: bool
    seed: int
    kept_index: np.ndarray | None = None  # [L] raw step index of each kept step
    source: str = "expert"
    # How to rebuild the simulator that replays ``states`` (task, morphology, scene options).
    env: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)


def _compressor() -> ZstdCodec:
    return ZstdCodec(level=3, checksum=True)


def write_array(path: Path, data: np.ndarray, frame_chunks: bool = False) -> None:
    """A zarr array at ``path``: one chunk per leading index if ``frame_chunks``, else one."""
    data = np.ascontiguousarray(data)
    chunks = (1, *data.shape[1:]) if frame_chunks else data.shape
    chunks = tuple(max(1, c) for c in chunks)
    arr = zarr.create_array(
        store=str(path),
        shape=data.shape,
        chunks=chunks,
        dtype=data.dtype,
        compressors=_compressor(),
        config={"write_empty_chunks": True},  # validate relies on every chunk file existing
        fill_value=0,
    )
    if data.size:
        arr[...] = data


def open_array(path: Path) -> zarr.Array:
    meta = Path(path) / "zarr.json"
    if not meta.is_file():
        raise DatasetError(f"missing array {path} (no zarr.json)")
    try:
        return zarr.open_array(str(path), mode="r")
    except Exception as e:  # JSONDecodeError, zarr's metadata errors, KeyError, TypeError
        raise DatasetError(f"{meta} is damaged ({type(e).__name__}: {e})") from None


def read_json(path: Path) -> dict[str, Any]:
    """A JSON object from ``path``; DatasetError naming the file if it is anything else."""
    try:
        obj = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DatasetError(f"missing {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path} is not valid JSON ({e})") from None
    except OSError as e:
        raise DatasetError(f"{path} cannot be read ({e})") from None
    if not isinstance(obj, dict):
        raise DatasetError(f"{path} must hold a JSON object, not {type(obj).__name__} {obj!r:.40}")
    return obj


@contextlib.contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """Yield a temp directory beside ``final``; rename it to ``final`` if the block succeeds.

    If ``final`` appeared meanwhile (another worker did the same job), the new copy is
    dropped: writers of one path produce the same content, so either copy is right.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_beside(final, TMP_PREFIX)
    tmp.mkdir()
    try:
        yield tmp
        try:
            os.rename(tmp, final)
        except OSError:
            if not final.exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_tmp(root: Path) -> int:
    """Delete ``.tmp-*`` leftovers of killed writers (whose pid is gone); returns how many."""
    removed = 0
    for tmp in Path(root).rglob(f"{TMP_PREFIX}*"):
        parts = tmp.name.split(".")
        pid = int(parts[-2]) if len(parts) >= 3 and parts[-2].isdigit() else None
        if pid is not None and _pid_alive(pid):
            continue
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        removed += 1
    return removed


class EpisodeStore:
    """Read and write one dataset directory (see the module docstring for the layout)."""

    def __init__(self, path: str | os.PathLike, create: bool = False):
        self.root = Path(path)
        manifest = self.root / MANIFEST
        if not manifest.is_file():
            if not create:
                raise DatasetError(
                    f"{self.root} is not an icwm dataset (no {MANIFEST}); "
                    "create one with `icwm data collect` or `icwm data import-hdf5`"
                )
            self.root.mkdir(parents=True, exist_ok=True)
            (self.root / "episodes").mkdir(exist_ok=True)
            (self.root / "SCHEMA.md").write_text(SCHEMA_MD)
            _write_json(manifest, {"format": FORMAT_NAME, "version": FORMAT_VERSION})
        meta = read_json(manifest)
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            raise DatasetError(
                f"{manifest}: format {meta.get('format')!r} v{meta.get('version')!r}, "
                f"this code reads {FORMAT_NAME!r} v{FORMAT_VERSION}"
            )

    # ---- paths --------------------------------------------------------------------------
    def episode_dir(self, episode_id: str) -> Path:
        return self.root / "episodes" / episode_id

    def view_dir(self, episode_id: str, key: str) -> Path:
        return self.episode_dir(episode_id) / "views" / key

    def probe_dir(self, strategy: str, key: str) -> Path:
        return self.root / "probes" / strategy / key

    @staticmethod
    def _complete(parent: Path) -> list[str]:
        if not parent.is_dir():
            return []
        return sorted(p.name for p in parent.iterdir() if p.is_dir() and p.name[0] != ".")

    # ---- episodes -----------------------------------------------------------------------
    def episode_ids(self) -> list[str]:
        return self._complete(self.root / "episodes")

    def has_episode(self, episode_id: str) -> bool:
        return self.episode_dir(episode_id).is_dir()

    def meta(self, episode_id: str) -> dict[str, Any]:
        """The episode's meta.json, its fields checked (DatasetError names file and field)."""
        from icwm.data.validation import check_meta

        return check_meta(self.episode_dir(episode_id) / "meta.json")

    def write_episode(self, ep: Episode) -> None:
        L = len(ep.actions)
        if ep.actions.shape != (L, 7) or ep.proprio.shape[0] != L or ep.states.shape[0] != L:
            raise ValueError(
                f"episode {ep.episode_id}: states {ep.states.shape}, actions "
                f"{ep.actions.shape}, proprio {ep.proprio.shape} must share L and actions [L, 7]"
            )
        kept = np.arange(L) if ep.kept_index is None else ep.kept_index
        with atomic_dir(self.episode_dir(ep.episode_id)) as tmp:
            write_array(tmp / "states", ep.states.astype(np.float64))
            write_array(tmp / "actions", ep.actions.astype(np.float32))
            write_array(tmp / "proprio", ep.proprio.astype(np.float32))
            write_array(tmp / "kept_index", np.asarray(kept, dtype=np.int32))
            (tmp / "views").mkdir()
            meta = dict(
                task=ep.task,
                instruction=ep.instruction,
                success=bool(ep.success),
                seed=int(ep.seed),
                length=L,
                source=ep.source,
                env=ep.env,
            )
            _write_json(tmp / "meta.json", meta)

    def read_episode(self, episode_id: str) -> Episode:
        d, m = self.episode_dir(episode_id), self.meta(episode_id)
        return Episode(
            episode_id=episode_id,
            states=open_array(d / "states")[...],
            actions=open_array(d / "actions")[...],
            proprio=open_array(d / "proprio")[...],
            kept_index=open_array(d / "kept_index")[...],
            task=m["task"],
            instruction=m["instruction"],
            success=m["success"],
            seed=m["seed"],
            source=m.get("source", "expert"),
            env=m.get("env", {}),
        )

    def read_actions(self, episode_id: str) -> np.ndarray:
        return open_array(self.episode_dir(episode_id) / "actions")[...]

    def read_proprio(self, episode_id: str) -> np.ndarray:
        return open_array(self.episode_dir(episode_id) / "proprio")[...]

    # ---- rejected runs (resume must not retry them) -------------------------------------
    def mark_rejected(self, episode_id: str, reason: str, **extra: Any) -> None:
        (self.root / "rejected").mkdir(exist_ok=True)
        _write_json(self.root / "rejected" / f"{episode_id}.json", {"reason": reason, **extra})

    def rejected_ids(self) -> list[str]:
        d = self.root / "rejected"
        return sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []

    # ---- views --------------------------------------------------------------------------
    def view_keys(self, episode_id: str) -> list[str]:
        return self._complete(self.episode_dir(episode_id) / "views")

    def has_view(self, episode_id: str, key: str) -> bool:
        return self.view_dir(episode_id, key).is_dir()

    def all_view_keys(self) -> list[str]:
        return sorted({k for e in self.episode_ids() for k in self.view_keys(e)})

    def view_meta(self, episode_id: str, key: str) -> dict[str, Any]:
        return read_json(self.view_dir(episode_id, key) / "meta.json")

    def write_view(
        self,
        episode_id: str,
        psi: dict[str, Any],
        key: str,
        images: np.ndarray | None = None,
        keypoints: np.ndarray | None = None,
    ) -> None:
        """images uint8 [L,H,W,3] and/or keypoints [L,K,2] rendered from states[t]."""
        L = self.meta(episode_id)["length"]
        if images is None and keypoints is None:
            raise ValueError("write_view needs images and/or keypoints")
        if images is not None and (
            images.dtype != np.uint8
            or images.shape[0] != L
            or images.ndim != 4
            or images.shape[-1] != 3
        ):
            raise ValueError(
                f"images must be uint8 [{L}, H, W, 3], got {images.dtype} {images.shape}"
            )
        if keypoints is not None and (
            keypoints.shape[0] != L or keypoints.ndim != 3 or keypoints.shape[-1] != 2
        ):
            raise ValueError(f"keypoints must be [{L}, K, 2], got {keypoints.shape}")
        modes = {}
        with atomic_dir(self.view_dir(episode_id, key)) as tmp:
            if images is not None:
                write_array(tmp / "images", images, frame_chunks=True)
                modes["rgb"] = list(images.shape[1:])
            if keypoints is not None:
                write_array(tmp / "keypoints", keypoints.astype(np.float32))
                modes["keypoints"] = list(keypoints.shape[1:])
            _write_json(tmp / "meta.json", {"psi": psi, "key": key, "modes": modes})

    def view_array(self, episode_id: str, key: str, obs_mode: str) -> zarr.Array:
        """The (lazy) zarr array of one view's observations: [L,H,W,3] or [L,K,2]."""
        if obs_mode not in OBS_ARRAYS:
            raise ValueError(f"obs_mode {obs_mode!r}: use one of {sorted(OBS_ARRAYS)}")
        path = self.view_dir(episode_id, key) / OBS_ARRAYS[obs_mode]
        if not path.is_dir():
            raise DatasetError(f"episode {episode_id} view {key} has no {obs_mode} observations")
        return open_array(path)

    # ---- probe pools --------------------------------------------------------------------
    def probe_keys(self, strategy: str) -> list[str]:
        return self._complete(self.root / "probes" / strategy)

    def probe_strategies(self) -> list[str]:
        return self._complete(self.root / "probes")

    def write_probes(self, strategy: str, key: str, pools: dict[str, Any], **meta: Any) -> None:
        """pools: obs mode ("rgb" / "keypoints") -> ``icwm.types.ClipPool`` recorded under
        ``key``; the modes are two renderings of the same motions (same actions)."""
        if not pools or set(pools) - set(OBS_ARRAYS):
            raise ValueError(f"pools must map obs modes {sorted(OBS_ARRAYS)} to ClipPools")
        first = next(iter(pools.values()))
        for mode, pool in pools.items():
            if not np.array_equal(pool.actions, first.actions):
                raise ValueError(f"probe pool {mode!r}: actions differ from the other mode's")
        with atomic_dir(self.probe_dir(strategy, key)) as tmp:
            write_array(tmp / "actions", first.actions.astype(np.float32))
            for mode, pool in pools.items():
                write_array(tmp / f"start_{OBS_ARRAYS[mode]}", pool.start_obs)
                write_array(tmp / f"end_{OBS_ARRAYS[mode]}", pool.end_obs)
            info = dict(
                psi=first.psi,
                key=key,
                strategy=strategy,
                modes=sorted(pools),
                n_clips=len(first),
                clip_steps=int(first.actions.shape[1]),
                **meta,
            )
            _write_json(tmp / "meta.json", info)

    def read_probes(self, strategy: str, key: str, obs_mode: str = "rgb") -> Any:
        """The probe pool of ``key`` as an ``icwm.types.ClipPool`` in ``obs_mode``."""
        from icwm.types import ClipPool

        d = self.probe_dir(strategy, key)
        if not d.is_dir():
            have = self.probe_keys(strategy)
            raise DatasetError(
                f"no {strategy!r} probe pool for {key} in {self.root}; have: {have or 'none'}"
            )
        m = read_json(d / "meta.json")
        if obs_mode not in m.get("modes", []):
            raise DatasetError(
                f"probe pool {strategy}/{key} has modes {m.get('modes')}, not {obs_mode!r}"
            )
        name = OBS_ARRAYS[obs_mode]
        return ClipPool(
            start_obs=open_array(d / f"start_{name}")[...],
            actions=open_array(d / "actions")[...],
            end_obs=open_array(d / f"end_{name}")[...],
            psi=m["psi"],
        )


def read_action_sequences(path: str | os.PathLike) -> list[np.ndarray]:
    """Every episode's actions, float32 [L, 7] each, in episode-id order (for tokenizer fits)."""
    store = EpisodeStore(path)
    return [store.read_actions(e) for e in store.episode_ids()]


def dir_size(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def validate(path: str | os.PathLike, views: list[str] | None = None, read_chunks: bool = True):
    """Check a dataset; raise DatasetError naming the first problem (see icwm.data.validation)."""
    from icwm.data import validation

    return validation.validate(path, views=views, read_chunks=read_chunks)


def info(path: str | os.PathLike) -> dict[str, Any]:
    """Episodes, steps, views, tasks, probe pools, size on disk (see icwm.data.validation)."""
    from icwm.data import validation

    return validation.info(path)
