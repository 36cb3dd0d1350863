"""Reader for robomimic / LIBERO demonstration files (HDF5), feeding the same
replay-and-render path as scripted-expert demos.

Layout read::

    data/                         attrs: env_args (JSON: env_name, env_kwargs, ...),
                                         problem_info (JSON, LIBERO: problem_name,
                                         language_instruction), total
    data/demo_<k>/states          [L, S] simulator states (replayed by `icwm data render`)
    data/demo_<k>/actions         [L, 7]
    data/demo_<k>/dones           [L] (optional; success = the last step is done)
    data/demo_<k>/obs/ee_pos [L,3], ee_ori [L,3], gripper_states [L,2] (optional -> proprio)

Images stored in ``obs/`` are not imported: views come from re-rendering the states,
which needs a simulator that can load them (the task's env).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from icwm.data.cleaning import CleaningCounts, clean_episode
from icwm.data.store import Episode, EpisodeStore
from icwm.errors import MissingPathError, UserError

log = logging.getLogger(__name__)
PROPRIO_PARTS = (("ee_pos", 3), ("ee_ori", 3), ("gripper_states", 2))  # 8 dims in all


@dataclasses.dataclass(frozen=True)
class HDF5Meta:
    env_name: str
    problem_name: str
    instruction: str
    env_args: dict[str, Any]
    num_demos: int


def _json_attr(attrs: Any, name: str) -> dict[str, Any]:
    raw = attrs.get(name)
    if raw is None:
        return {}
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError) as e:
        raise UserError(f"attribute {name!r} of /data is not JSON ({e})") from None


def _demo_keys(data: Any) -> list[str]:
    keys = [k for k in data if re.fullmatch(r"demo_\d+", k)]
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def _instruction_from_name(path: Path) -> str:
    # LIBERO names files after the instruction: "pick_up_the_black_bowl_..._demo.hdf5"
    stem = re.sub(r"_demo$", "", path.stem)
    stem = re.sub(r"^([A-Z0-9_]+_SCENE\d+_)", "", stem)
    return stem.replace("_", " ")


def _open(path: str | Path):
    import h5py

    path = Path(path)
    if not path.is_file():
        raise MissingPathError(f"no HDF5 file at {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:  # not HDF5, truncated
        raise UserError(f"{path} is not a readable HDF5 file ({e})") from None
    if "data" not in f:
        f.close()
        raise UserError(f"{path}: not a robomimic/LIBERO file (no /data group)")
    return f


def read_hdf5_meta(path: str | Path) -> HDF5Meta:
    with _open(path) as f:
        data = f["data"]
        env_args = _json_attr(data.attrs, "env_args")
        problem = _json_attr(data.attrs, "problem_info")
        return HDF5Meta(
            env_name=str(env_args.get("env_name", "")),
            problem_name=str(problem.get("problem_name", "")),
            instruction=str(problem.get("language_instruction", ""))
            or _instruction_from_name(Path(path)),
            env_args=env_args,
            num_demos=len(_demo_keys(data)),
        )


def _proprio(obs: Any, length: int) -> np.ndarray:
    """[L, 8] from ee_pos, ee_ori, gripper_states; zeros (and a warning) if absent."""
    if obs is None or not all(name in obs for name, _ in PROPRIO_PARTS):
        log.warning("demo has no obs/{ee_pos, ee_ori, gripper_states}: proprio set to zeros")
        return np.zeros((length, 8), np.float32)
    parts = [
        np.asarray(obs[name], np.float32).reshape(length, -1)[:, :n] for name, n in PROPRIO_PARTS
    ]
    return np.concatenate(parts, axis=1)


def iter_hdf5_episodes(path: str | Path, task: str | None = None) -> Iterator[Episode]:
    """Every demo in the file as an Episode (uncleaned; ``seed`` is the demo number)."""
    meta = read_hdf5_meta(path)
    task = task or meta.problem_name or meta.env_name or Path(path).stem
    with _open(path) as f:
        data = f["data"]
        for k in _demo_keys(data):
            demo = data[k]
            for field in ("states", "actions"):
                if field not in demo:
                    raise UserError(f"{path}: /data/{k} has no {field!r} dataset")
            states = np.asarray(demo["states"], np.float64)
            actions = np.asarray(demo["actions"], np.float32)
            if actions.ndim != 2 or actions.shape[1] != 7 or len(states) != len(actions):
                raise UserError(
                    f"{path}: /data/{k} states {states.shape} / actions {actions.shape}: "
                    "expected [L, S] and [L, 7]"
                )
            dones = np.asarray(demo["dones"]) if "dones" in demo else None
            success = bool(dones[-1]) if dones is not None and len(dones) else True
            yield Episode(
                episode_id=f"{Path(path).stem}-{k}",
                states=states,
                actions=actions,
                proprio=_proprio(demo.get("obs"), len(actions)),
                task=task,
                instruction=meta.instruction,
                success=success,
                seed=int(k.split("_")[1]),
                source=f"hdf5:{Path(path).name}",
            )


def import_hdf5(
    path: str | Path, store: EpisodeStore, task: str | None = None, clean: bool = True
) -> tuple[int, int, CleaningCounts]:
    """Write the file's demos into ``store`` (cleaned); skip those already there.
    Returns (written, skipped, cleaning counts)."""
    written = skipped = 0
    counts = CleaningCounts()
    done = set(store.episode_ids()) | set(store.rejected_ids())
    for ep in iter_hdf5_episodes(path, task):
        if ep.episode_id in done:
            skipped += 1
            continue
        if not clean:
            store.write_episode(ep)
            written += 1
            continue
        keep, c = clean_episode(ep.actions, ep.success)
        counts += c
        if keep is None or len(keep) == 0:
            store.mark_rejected(ep.episode_id, "failed" if keep is None else "all no-op")
            continue
        ep = dataclasses.replace(
            ep,
            states=ep.states[keep],
            actions=ep.actions[keep],
            proprio=ep.proprio[keep],
            kept_index=keep,
        )
        store.write_episode(ep)
        written += 1
    return written, skipped, counts
