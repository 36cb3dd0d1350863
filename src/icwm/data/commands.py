"""``icwm data ...``: collect, render, probe, import-hdf5, validate, info.

Every job is resumable: rerunning it skips what is already complete on disk (episodes,
views, probe pools are each written atomically), so an interrupted run loses at most the
unit of work in flight.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from icwm.data.cleaning import CleaningCounts, clean_episode

# The render and probe jobs live in icwm.data.rendering; re-exported so the CLI finds them.
from icwm.data.rendering import ProbeConfig, RenderConfig, probe, render  # noqa: F401
from icwm.data.settings import check_settings
from icwm.data.store import MANIFEST, DatasetError, Episode, EpisodeStore, remove_stale_tmp
from icwm.envs.psi import Morphology, SystemConfig
from icwm.envs.tasks import LayoutName
from icwm.errors import check_choice, check_min, check_range
from icwm.hashing import not_hashed


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Run scripted experts and record states, actions, proprio (no images)."""

    out: str = not_hashed()  # dataset directory (created if missing)
    tasks: str = "reach"  # suite ("reach", "push", "pick_place", "all"), task, or comma list
    episodes: int = 20  # seeds per task: seed_start .. seed_start + episodes - 1
    seed_start: int = 0
    link_scale: float = 1.0  # morphology the demos are recorded with
    spacer_m: float = 0.0
    distractors: int = 0
    table_texture: str = "default"
    max_steps: int | None = None  # None: the task's default
    clean: bool = True  # OpenVLA cleaning: drop failed episodes and no-op steps
    # Start the TCP up to this far from home (TabletopConfig.start_spread_m): longer demos
    # that cover the states a drifting policy visits. 0: the evaluation's home pose.
    start_spread_m: float = 0.0
    layout: LayoutName = "box"  # object placement region (TabletopConfig.layout)
    # Delete the dataset at --out first. Without it, a rerun resumes (finished seeds are
    # skipped) and is refused if the settings that shape an episode differ.
    overwrite: bool = False

    def __post_init__(self) -> None:
        from icwm.envs.scene import MAX_DISTRACTORS, TABLE_TEXTURES
        from icwm.envs.tasks import LAYOUTS, resolve_tasks

        resolve_tasks(self.tasks)
        check_min("CollectConfig", "episodes", self.episodes, 1)
        check_min("CollectConfig", "seed_start", self.seed_start, 0)
        Morphology(link_scale=self.link_scale, spacer_m=self.spacer_m)
        check_range("CollectConfig", "distractors", self.distractors, 0, MAX_DISTRACTORS)
        check_choice("CollectConfig", "table_texture", self.table_texture, TABLE_TEXTURES)
        if self.max_steps is not None:
            check_min("CollectConfig", "max_steps", self.max_steps, 1)
        check_range("CollectConfig", "start_spread_m", self.start_spread_m, 0.0, 0.2)
        check_choice("CollectConfig", "layout", self.layout, LAYOUTS)

    def settings(self) -> dict[str, Any]:
        """What shapes an episode beyond its id (task, seed, morphology): a resume into
        the same dataset must use the same."""
        names = ("distractors", "table_texture", "max_steps", "start_spread_m", "layout", "clean")
        return {n: getattr(self, n) for n in names}


def episode_id(task: str, seed: int, morphology: Morphology) -> str:
    tag = (
        ""
        if morphology == Morphology()
        else f"-ls{morphology.link_scale:.2f}-sp{morphology.spacer_m:.3f}"
    )
    return f"{task}{tag}-s{seed:06d}"


def run_expert(env, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """One expert rollout -> states [L,S], actions [L,7], proprio [L,8] (each before step
    t), success."""
    from icwm.envs.experts import expert_for

    obs, info = env.reset(seed=seed)
    expert = expert_for(env)
    expert.reset()
    states, actions, proprio = [], [], []
    success = bool(info.get("success", False))
    for _ in range(env.max_steps):
        states.append(env.get_state())
        proprio.append(obs["proprio"])
        action = np.asarray(expert.act(env), np.float32)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        success = bool(info["success"])
        if terminated or truncated:
            break
    return np.array(states), np.array(actions), np.array(proprio), success


def collect(cfg: CollectConfig) -> CleaningCounts:
    """Record scripted-expert demonstrations (resumes: finished seeds are skipped)."""
    from icwm.envs.tabletop import TabletopConfig, TabletopEnv
    from icwm.envs.tasks import resolve_tasks

    tasks = resolve_tasks(cfg.tasks)
    morph = Morphology(link_scale=cfg.link_scale, spacer_m=cfg.spacer_m)
    if cfg.overwrite and (Path(cfg.out) / MANIFEST).is_file():
        shutil.rmtree(cfg.out)
    store = EpisodeStore(cfg.out, create=True)
    remove_stale_tmp(store.root)
    ids = store.episode_ids()
    first = (store.meta(ids[0]).get("env") or None) if ids else None  # unrecorded: older data
    check_settings(store, "collect", cfg.settings(), fallback=first)
    done = set(store.episode_ids()) | set(store.rejected_ids())
    jobs = [(t, s) for t in tasks for s in range(cfg.seed_start, cfg.seed_start + cfg.episodes)]
    todo = [(t, s) for t, s in jobs if episode_id(t, s, morph) not in done]
    print(f"collect: {len(jobs)} episodes requested, {len(jobs) - len(todo)} already done")
    counts = CleaningCounts()
    envs: dict[str, TabletopEnv] = {}
    env_meta = dict(
        morphology=dataclasses.asdict(morph),
        distractors=cfg.distractors,
        table_texture=cfg.table_texture,
        max_steps=cfg.max_steps,
        start_spread_m=cfg.start_spread_m,
        layout=cfg.layout,
    )
    for task, seed in tqdm(todo, desc="collect", unit="ep"):
        if task not in envs:
            tcfg = TabletopConfig(
                task=task,
                image_size=64,
                obs_mode="keypoints",
                psi=SystemConfig(morphology=morph),
                max_steps=cfg.max_steps,
                distractors=cfg.distractors,
                table_texture=cfg.table_texture,
                start_spread_m=cfg.start_spread_m,
                layout=cfg.layout,
            )
            envs[task] = TabletopEnv(tcfg)
        env = envs[task]
        eid = episode_id(task, seed, morph)
        states, actions, proprio, success = run_expert(env, seed)
        keep = np.arange(len(actions))
        if cfg.clean:
            keep, c = clean_episode(actions, success)
            counts += c
            if keep is None or len(keep) == 0:
                store.mark_rejected(
                    eid, "failed" if keep is None else "all no-op", steps=len(actions)
                )
                continue
        ep = Episode(
            episode_id=eid,
            states=states[keep],
            actions=actions[keep],
            proprio=proprio[keep],
            task=task,
            instruction=env.instruction,
            success=success,
            seed=seed,
            kept_index=keep,
            env={"task": task, **env_meta},
        )
        store.write_episode(ep)
    for env in envs.values():
        env.close()
    print(f"collect: {counts.summary()}")
    print(
        f"collect: dataset now has {len(store.episode_ids())} episodes, "
        f"{len(store.rejected_ids())} rejected runs"
    )
    return counts


@dataclasses.dataclass(frozen=True)
class ImportHDF5Config:
    """Import robomimic/LIBERO HDF5 demonstrations (then `icwm data render` them)."""

    files: tuple[str, ...]  # one or more .hdf5 files
    out: str
    task: str | None = None  # task name to record (default: the file's problem_name)
    clean: bool = True


def import_hdf5(cfg: ImportHDF5Config) -> None:
    """Read robomimic/LIBERO HDF5 demos into a dataset (resumes: known demos skipped)."""
    from icwm.data import hdf5

    store = EpisodeStore(cfg.out, create=True)
    check_settings(store, "import-hdf5", {"clean": cfg.clean})
    total = CleaningCounts()
    for path in cfg.files:
        written, skipped, counts = hdf5.import_hdf5(path, store, task=cfg.task, clean=cfg.clean)
        total += counts
        print(f"import-hdf5: {path}: {written} written, {skipped} already present")
    if cfg.clean:
        print(f"import-hdf5: {total.summary()}")


@dataclasses.dataclass(frozen=True)
class ValidateConfig:
    """Check a dataset and name the first problem."""

    path: str
    views: tuple[str, ...] | None = None  # psi keys every episode must have (default: all seen)
    quick: bool = False  # check chunk files exist but do not decode them


def validate(cfg: ValidateConfig) -> None:
    """Check every episode, view and probe pool; exit 1 naming the first problem."""
    from icwm.data.store import validate as validate_store

    try:
        summary = validate_store(cfg.path, views=cfg.views, read_chunks=not cfg.quick)
    except DatasetError as e:
        print(f"INVALID: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"OK: {json.dumps(summary)}")


@dataclasses.dataclass(frozen=True)
class InfoConfig:
    """Summarise a dataset."""

    path: str
    format: Literal["text", "json"] = "text"


def info(cfg: InfoConfig) -> None:
    """Episodes, steps, views, tasks, probe pools and size on disk."""
    from icwm.data.store import info as store_info

    summary = store_info(cfg.path)
    if cfg.format == "json":
        print(json.dumps(summary, indent=1))
        return
    print(f"dataset   {summary['path']}")
    print(f"episodes  {summary['episodes']} ({summary['rejected']} rejected runs)")
    print(f"steps     {summary['steps']}")
    print(f"size      {summary['size_bytes'] / 1e6:.1f} MB")
    print("tasks     " + ", ".join(f"{t} ({n})" for t, n in summary["tasks"].items()))
    print(f"views     {len(summary['views'])}")
    for key, n in summary["views"].items():
        print(f"  {key}  {n} episodes")
    for strategy, n in summary["probe_pools"].items():
        print(f"probes    {strategy}: {n} pools")
