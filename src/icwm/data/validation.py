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
    except Exception:  # zstd length/checksum errors surface as RuntimeError: find the chunk
        pass
    for idx in itertools.product(*grid):
        block = tuple(slice(i * c, (i + 1) * c) for i, c in zip(idx, chunks, strict=True))
        try:
            arr[block]
        except Exception as e:
            chunk_file = path / "c" / Path(*map(str, idx)) if idx else path / "c"
            raise DatasetError(
                f"{what}: chunk file {chunk_file} is corrupted or truncated ({e})"
            ) from None
    raise DatasetError(f"{what}: {path} cannot be decoded")  # every chunk alone decodes


# meta.json fields of an episode and their types (bool is an int: checked first)
META_FIELDS = {"task": str, "instruction": str, "success": bool, "seed": int, "length": int}


def check_meta(path: Path) -> dict[str, Any]:
    """An episode's meta.json, its fields present and typed; DatasetError naming the file
    and the field otherwise."""
    meta = read_json(path)
    for field, tp in META_FIELDS.items():
        if field not in meta:
            raise DatasetError(f"{path}: lacks field {field!r}")
        value = meta[field]
        wrong_bool = isinstance(value, bool) != (tp is bool)
        if not isinstance(value, tp) or wrong_bool:
            raise DatasetError(f"{path}: field {field!r} must be {tp.__name__}, got {value!r:.40}")
    if meta["length"] < 0:
        raise DatasetError(f"{path}: field 'length' must be >= 0, got {meta['length']}")
    return meta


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
        meta = check_meta(d / "meta.json")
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
            vpath = store.view_dir(eid, key) / "meta.json"
            vmeta = read_json(vpath)
            if "psi" not in vmeta:
                raise DatasetError(f"{vpath}: lacks field 'psi'")
            modes = vmeta.get("modes", {})
            if not isinstance(modes, dict) or not all(isinstance(t, list) for t in modes.values()):
                raise DatasetError(
                    f"{vpath}: field 'modes' must map modes to shapes, got {modes!r}"
                )
            for mode, tail in modes.items():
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
            modes = pmeta.get("modes", [])
            if not isinstance(modes, list) or not set(modes) <= set(OBS_ARRAYS):
                raise DatasetError(
                    f"{d / 'meta.json'}: field 'modes' must list modes of {sorted(OBS_ARRAYS)}, "
                    f"got {modes!r}"
                )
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
        meta = check_meta(store.episode_dir(eid) / "meta.json")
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
