"""``validate`` (name the first problem of a dataset) and ``info`` (what is in it).

Reached through ``icwm.data.store.validate`` / ``icwm.data.store.info``.
"""

from __future__ import annotations

import collections
import itertools
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from icwm.data.store import OBS_ARRAYS, DatasetError, EpisodeStore, dir_size, open_array, read_json

EPISODE_ARRAYS = {  # name -> (ndim, trailing shape or None, dtype kind)
    "states": (2, None, "f"),
    "actions": (2, (7,), "f"),
    "proprio": (2, (8,), "f"),
    "kept_index": (1, (), "i"),
}


def _check_array(
    path: Path, what: str, length: int | None, ndim: int, tail, kind: str, read: bool
) -> np.ndarray | Any:
    """Open the zarr array at ``path``; check its shape and that every chunk is present and
    decodes (zarr would silently return zeros for a missing chunk file)."""
    arr = open_array(path)
    shape = arr.shape
    if len(shape) != ndim or (tail is not None and tuple(shape[1:]) != tuple(tail)):
        want = f"[{'L' if length is None else length}, {', '.join(map(str, tail or ('...',)))}]"
        raise DatasetError(f"{what}: wrong shape {list(shape)}, expected {want}")
    if length is not None and shape[0] != length:
        raise DatasetError(f"{what}: length {shape[0]} but meta.json says {length}")
    if arr.dtype.kind != kind:
        raise DatasetError(f"{what}: dtype {arr.dtype}, expected kind {kind!r}")
    chunks = arr.chunks
    grid = [range(math.ceil(s / c)) if s else range(0) for s, c in zip(shape, chunks, strict=True)]
    for idx in itertools.product(*grid):
        chunk_file = path / "c" / Path(*map(str, idx)) if idx else path / "c"
        if not chunk_file.is_file():
            raise DatasetError(f"{what}: chunk {'/'.join(map(str, idx))} is missing (truncated)")
    if not read:
        return arr
    try:
        return arr[...]
    except Exception as e:  # zstd length/checksum errors surface as RuntimeError
        raise DatasetError(f"{what}: a chunk is corrupted or truncated ({e})") from None


def validate(
    path: str | os.PathLike, views: list[str] | None = None, read_chunks: bool = True
) -> dict[str, Any]:
    """Check every episode, view and probe pool; raise DatasetError naming the first problem.

    views: psi keys every episode must have (None: the union of views in the dataset).
    read_chunks: decode every chunk (catches corruption), not only check they exist.
    Returns a summary (episodes, views, steps) when the dataset is sound.
    """
    store = EpisodeStore(path)
    ids = store.episode_ids()
    if not ids:
        raise DatasetError(f"{store.root}: no episodes")
    expected = list(views) if views is not None else store.all_view_keys()
    frame_shapes: dict[tuple[str, str], tuple[int, ...]] = {}
    steps = 0
    for eid in tqdm(ids, desc="validate", unit="ep", leave=False):
        d = store.episode_dir(eid)
        meta = read_json(d / "meta.json")
        for field in ("task", "instruction", "success", "seed", "length"):
            if field not in meta:
                raise DatasetError(f"episode {eid}: meta.json lacks {field!r}")
        L = meta["length"]
        steps += L
        for name, (ndim, tail, kind) in EPISODE_ARRAYS.items():
            _check_array(d / name, f"episode {eid} {name}", L, ndim, tail, kind, read_chunks)
        have = store.view_keys(eid)
        for key in expected:
            if key not in have:
                raise DatasetError(
                    f"episode {eid}: missing view {key} (has {len(have)} of {len(expected)};"
                    " rerun `icwm data render` to fill it in)"
                )
        for key in have:
            vmeta = read_json(store.view_dir(eid, key) / "meta.json")
            if "psi" not in vmeta:
                raise DatasetError(f"episode {eid} view {key}: meta.json lacks 'psi'")
            for mode, tail in vmeta.get("modes", {}).items():
                if mode not in OBS_ARRAYS:
                    raise DatasetError(f"episode {eid} view {key}: unknown obs mode {mode!r}")
                what = f"episode {eid} view {key} {OBS_ARRAYS[mode]}"
                prev = frame_shapes.setdefault((key, mode), tuple(tail))
                if tuple(tail) != prev:
                    raise DatasetError(f"{what}: frame shape {tail}, other episodes {list(prev)}")
                kind = "u" if mode == "rgb" else "f"
                _check_array(
                    store.view_dir(eid, key) / OBS_ARRAYS[mode],
                    what,
                    L,
                    len(tail) + 1,
                    tail,
                    kind,
                    read_chunks,
                )
    n_pools = 0
    for strategy in store.probe_strategies():
        for key in store.probe_keys(strategy):
            d = store.probe_dir(strategy, key)
            what = f"probe pool {strategy}/{key}"
            pmeta = read_json(d / "meta.json")
            actions = _check_array(d / "actions", f"{what} actions", None, 3, None, "f", False)
            m = actions.shape[0]
            _check_array(d / "actions", f"{what} actions", m, 3, None, "f", read_chunks)
            for mode in pmeta.get("modes", []):
                name = OBS_ARRAYS[mode]
                start = open_array(d / f"start_{name}")
                tail, kind = tuple(start.shape[1:]), start.dtype.kind
                for part in ("start", "end"):
                    _check_array(
                        d / f"{part}_{name}",
                        f"{what} {part}_{name}",
                        m,
                        start.ndim,
                        tail,
                        kind,
                        read_chunks,
                    )
            n_pools += 1
    return {"episodes": len(ids), "steps": steps, "views": len(expected), "probe_pools": n_pools}


def info(path: str | os.PathLike) -> dict[str, Any]:
    """Episodes, steps, views (episodes per view), tasks, probe pools, size on disk."""
    store = EpisodeStore(path)
    ids = store.episode_ids()
    tasks: collections.Counter[str] = collections.Counter()
    views: collections.Counter[str] = collections.Counter()
    steps = 0
    for eid in ids:
        meta = store.meta(eid)
        tasks[meta["task"]] += 1
        steps += meta["length"]
        views.update(store.view_keys(eid))
    probes = {s: len(store.probe_keys(s)) for s in store.probe_strategies()}
    return {
        "path": str(store.root),
        "episodes": len(ids),
        "steps": steps,
        "rejected": len(store.rejected_ids()),
        "tasks": dict(sorted(tasks.items())),
        "views": dict(sorted(views.items())),
        "probe_pools": probes,
        "size_bytes": dir_size(store.root),
    }
