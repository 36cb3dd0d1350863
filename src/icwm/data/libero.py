"""LIBERO demonstrations: scripted-expert collection into robomimic HDF5 files, and the
replay of such files (official LIBERO demos have the same layout) into an icwm dataset,
re-rendered from a rig of viewpoints.

Replay follows OpenVLA's regeneration of the LIBERO datasets: ``set_init_state`` to the
demo's first state, 10 no-op settle steps (``LiberoEnv.reset``), then the demo's
*actions* with no-op steps dropped (``icwm.data.cleaning``), keeping only replays that
succeed. The states recorded during that replay are what get rendered, so every view
shows the same trajectory. Work is split per demo over spawned worker processes (each
builds its own env, EGL contexts do not survive fork); an episode and each of its views
are written atomically by the store, so an interrupted run resumes where it stopped.

This is data work, so it lives in ``icwm.data`` (it writes the episode store); the envs
layer below keeps the simulator, the experts and ``run_expert_episode``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from icwm.data.cleaning import noop_keep_indices
from icwm.data.store import Episode, EpisodeStore, remove_stale_tmp
from icwm.envs.libero.experts import run_expert_episode
from icwm.envs.psi import CameraConfig, SystemConfig, camera_rig

__all__ = ["CollectConfig", "ReplayConfig", "collect", "replay", "replay_demo",
           "replay_env", "run_expert_episode", "write_robomimic_hdf5"]  # fmt: skip


def write_robomimic_hdf5(path: str | Path, task, demos: list[dict[str, Any]]) -> Path:
    """Demos in the layout of LIBERO's released files (``data/demo_k/{states, actions,
    dones, rewards, obs/{ee_pos, ee_ori, gripper_states}}``), written atomically."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {"env_name": task.name, "type": 1, "env_kwargs": {"bddl_file": task.bddl_file}}
        )
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": task.task_id, "language_instruction": task.instruction}
        )
        data.attrs["total"] = int(sum(len(d["actions"]) for d in demos))
        for k, d in enumerate(demos):
            g = data.create_group(f"demo_{k}")
            n = len(d["actions"])
            g.attrs["num_samples"] = n
            g.create_dataset("states", data=d["states"])
            g.create_dataset("actions", data=d["actions"])
            dones = np.zeros(n, np.uint8)
            dones[-1] = int(d["success"])
            g.create_dataset("dones", data=dones)
            g.create_dataset("rewards", data=dones.astype(np.float32))
            obs = g.create_group("obs")
            obs.create_dataset("ee_pos", data=d["proprio"][:, :3])
            obs.create_dataset("ee_ori", data=d["proprio"][:, 3:6])
            obs.create_dataset("gripper_states", data=d["proprio"][:, 6:8])
    os.replace(tmp, path)
    return path


def replay_demo(env, states: np.ndarray, actions: np.ndarray) -> dict[str, Any]:
    """OpenVLA-style replay: init state, settle (env.reset), no-op-filtered actions.
    -> states/actions/proprio of the kept steps (before each), kept_index, success."""
    keep = noop_keep_indices(actions)
    obs, _ = env.reset(init_state=np.asarray(states[0]))
    rec: dict[str, list] = {"states": [], "actions": [], "proprio": []}
    success = False
    for t in keep:
        rec["states"].append(env.get_state())
        rec["proprio"].append(obs["proprio"])
        rec["actions"].append(actions[t])
        obs, _, success, _, _ = env.step(actions[t])
        if success:
            break
    n = len(rec["states"])
    return {
        "states": np.array(rec["states"]),
        "actions": np.array(rec["actions"], np.float32),
        "proprio": np.array(rec["proprio"], np.float32),
        "kept_index": keep[:n],
        "success": bool(success),
    }


def replay_env(task_id: str, image_size: int, render_size: int):
    """A state-only LIBERO scene to replay and render demos in (``shared_env``: one per
    process and task, reconfigured after); ``icwm.data.rendering`` renders with it too."""
    from icwm.envs.libero.env import LiberoConfig, shared_env

    cfg = LiberoConfig(
        task=task_id, image_size=image_size, render_size=render_size, obs_mode="state"
    )
    return shared_env(cfg)


def replay_job(args: tuple) -> int:
    """Worker: replay one demo into the store (or reject it), then render missing views.
    Returns the number of frames rendered."""
    root, hdf5_path, demo_key, task_id, psis, image_size, render_size = args
    import h5py

    store = EpisodeStore(root)
    eid = f"{Path(hdf5_path).stem}-{demo_key}"
    env = replay_env(task_id, image_size, render_size)
    if eid not in store.episode_ids():
        with h5py.File(hdf5_path, "r") as f:
            demo = f["data"][demo_key]
            states, actions = np.asarray(demo["states"]), np.asarray(demo["actions"])
        r = replay_demo(env, states, actions)
        if not r["success"]:
            store.mark_rejected(eid, "replay failed", steps=len(r["actions"]))
            return 0
        store.write_episode(
            Episode(
                episode_id=eid, states=r["states"], actions=r["actions"], proprio=r["proprio"],
                task=task_id, instruction=env.instruction, success=True,
                seed=int(demo_key.split("_")[1]), kept_index=r["kept_index"],
                source=f"hdf5:{Path(hdf5_path).name}", env={"backend": "libero", "task": task_id},
            )
        )  # fmt: skip
    configs = [SystemConfig.from_dict(p) for p in psis]
    todo = [c for c in configs if not store.has_view(eid, c.key)]
    if not todo:
        return 0
    from icwm.data.store import open_array

    states = open_array(store.episode_dir(eid) / "states")[...]
    frames = []
    for s in states:
        env.set_state(s)
        frames.append(env.render_views(todo, "rgb"))
    stacked = np.stack(frames, axis=1)  # [V, L, H, W, 3]
    for v, psi in enumerate(todo):
        store.write_view(eid, psi.to_dict(), psi.key, images=stacked[v])
    return len(states) * len(todo)


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """Replay robomimic/LIBERO HDF5 demos into a dataset, rendered from a camera rig."""

    files: tuple[str, ...]  # .hdf5 files (official LIBERO demos or write_robomimic_hdf5's)
    out: str  # dataset directory (created if missing; rerun resumes)
    task: str = ""  # "suite:index"; "": the file's problem_info.problem_name
    azimuths: str = "train"  # split, degrees "45,135" (0 = LIBERO's agentview), or "none"
    image_size: int = 224
    render_size: int = 256
    workers: int = 0  # processes; 0: one per CPU core
    max_demos: int = 0  # per file; 0: all


def _task_of(path: str, override: str) -> str:
    if override:
        return override
    from icwm.data.hdf5 import read_hdf5_meta
    from icwm.envs.libero.suites import resolve_tasks

    meta = read_hdf5_meta(path)
    if ":" in meta.problem_name:
        return meta.problem_name
    # An official file: its stem is the task name; find it in the four suites.
    name = Path(path).stem.removesuffix("_demo")
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):
        for tid in resolve_tasks(suite):
            from icwm.envs.libero.suites import get_task

            if get_task(tid).name == name:
                return tid
    raise ValueError(f"{path}: cannot tell its LIBERO task; pass --task suite:index")


def replay(cfg: ReplayConfig) -> int:
    """Replay and render everything missing; returns the frames rendered."""
    import h5py

    from icwm.data.rendering import _run_jobs

    store = EpisodeStore(cfg.out, create=True)
    remove_stale_tmp(store.root)
    base = SystemConfig(camera=CameraConfig(azimuth_deg=0.0))
    # "none": replay only (the episodes' states; ``icwm data render`` renders them later)
    rig = [] if cfg.azimuths == "none" else camera_rig(cfg.azimuths, base)
    psis = [p.to_dict() for p in rig]
    rejected = set(store.rejected_ids())
    jobs = []
    for path in cfg.files:
        task_id = _task_of(path, cfg.task)
        with h5py.File(path, "r") as f:
            keys = sorted(f["data"], key=lambda k: int(k.split("_")[1]))
            lengths = {k: len(f["data"][k]["actions"]) for k in keys}
        keys = keys[: cfg.max_demos] if cfg.max_demos else keys
        for k in keys:
            eid = f"{Path(path).stem}-{k}"
            if eid in rejected:
                continue
            have = eid in store.episode_ids() and all(
                store.has_view(eid, SystemConfig.from_dict(p).key) for p in psis
            )
            if not have:
                jobs.append((str(store.root), path, k, task_id, psis, cfg.image_size,
                             cfg.render_size, lengths[k] * len(psis)))  # fmt: skip
    print(f"libero replay: {len(jobs)} demos to replay/render x {len(psis)} views")
    if jobs:
        weights = [j[-1] for j in jobs]
        _run_jobs(replay_job, [j[:-1] for j in jobs], weights, cfg.workers, "replay", "frame")
    print(f"libero replay: dataset has {len(store.episode_ids())} episodes, "
          f"{len(store.rejected_ids())} rejected replays")  # fmt: skip
    return len(jobs)


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Scripted-expert demos per task into robomimic HDF5 files (one per task)."""

    out: str  # directory of <task name>_demo.hdf5 files
    tasks: str = "libero_object"  # suite, alias, task id, or comma list
    episodes: int = 10  # fixed init states first_episode .. first_episode + episodes - 1
    first_episode: int = 0
    workers: int = 0
    keep_failed: bool = False  # also write failed runs (dones[-1] = 0)


def collect_job(args: tuple) -> tuple[str, int, int]:
    """Worker: one task's demos -> its HDF5 file. Returns (task id, successes, runs)."""
    out, task_id, first, n, keep_failed = args
    from icwm.envs.libero.suites import get_task

    env = replay_env(task_id, 64, 64)
    task = get_task(task_id)
    demos = [run_expert_episode(env, i) for i in range(first, first + n)]
    wins = sum(d["success"] for d in demos)
    keep = demos if keep_failed else [d for d in demos if d["success"]]
    if keep:
        write_robomimic_hdf5(Path(out) / f"{task.name}_demo.hdf5", task, keep)
    return task_id, wins, n


def collect(cfg: CollectConfig) -> dict[str, tuple[int, int]]:
    """Run the experts (a task whose file exists is skipped) and print success per task."""
    import multiprocessing as mp

    from tqdm import tqdm

    from icwm.envs.libero.suites import get_task, resolve_tasks

    jobs = []
    for tid in resolve_tasks(cfg.tasks):
        if not (Path(cfg.out) / f"{get_task(tid).name}_demo.hdf5").is_file():
            jobs.append((cfg.out, tid, cfg.first_episode, cfg.episodes, cfg.keep_failed))
    print(f"libero collect: {len(jobs)} tasks to run x {cfg.episodes} episodes")
    results: dict[str, tuple[int, int]] = {}
    n = max(1, min(cfg.workers or os.cpu_count() or 1, len(jobs) or 1))
    with tqdm(total=len(jobs), desc="collect", unit="task") as bar:

        def record(res: tuple[str, int, int]) -> None:
            results[res[0]] = res[1:]
            bar.write(f"{res[0]}: {res[1]}/{res[2]} expert successes")
            bar.update()

        if n == 1:
            for job in jobs:
                record(collect_job(job))
        else:
            with mp.get_context("spawn").Pool(n) as pool:
                for res in pool.imap_unordered(collect_job, jobs):
                    record(res)
    return results
