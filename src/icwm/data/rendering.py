"""``icwm data render`` and ``icwm data probe``: the image-producing jobs.

Rendering replays the recorded *states* (not the actions) with ``env.set_state`` and
renders every camera of the rig for each state in one call, so every view shows exactly
the same trajectory. Work is split by episode over worker processes (each builds its own
env; 'spawn' because GL contexts do not survive fork); each (episode, view) is written
atomically, so a rerun renders only what is missing.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from icwm.data.store import EpisodeStore, open_array, remove_stale_tmp
from icwm.envs.psi import CameraConfig, Morphology, SystemConfig, camera_rig

MODES = {"both": ("rgb", "keypoints"), "rgb": ("rgb",), "keypoints": ("keypoints",)}


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Replay recorded demos and render every step from a rig of cameras."""

    path: str
    azimuths: str = "train"  # split ("train", "heldout", "all") or degrees "45,135"
    elevation_deg: float = CameraConfig.elevation_deg
    distance: float = CameraConfig.distance
    fovy_deg: float = CameraConfig.fovy_deg
    image_size: int = 96
    modes: Literal["both", "rgb", "keypoints"] = "both"
    workers: int = 0  # processes; 0: one per CPU core
    tasks: str | None = None  # only episodes of these tasks (comma list); None: all


def _cameras(azimuths: str, elevation: float, distance: float, fovy: float) -> list[CameraConfig]:
    base = SystemConfig(
        camera=CameraConfig(elevation_deg=elevation, distance=distance, fovy_deg=fovy)
    )
    return [p.camera for p in camera_rig(azimuths, base)]


def _n_workers(requested: int, n_jobs: int) -> int:
    return max(1, min(requested or os.cpu_count() or 1, n_jobs))


_ENVS: dict[str, Any] = {}  # per-process env cache, keyed by the env's JSON description


def _env_for(env_meta: dict[str, Any], image_size: int, obs_mode: str, psi: SystemConfig):
    """A TabletopEnv able to replay an episode recorded with ``env_meta`` (cached)."""
    import json

    from icwm.envs.tabletop import TabletopConfig, TabletopEnv

    key = json.dumps([env_meta, image_size, obs_mode, psi.to_dict()], sort_keys=True)
    if key not in _ENVS:
        cfg = TabletopConfig(
            task=env_meta["task"],
            image_size=image_size,
            obs_mode=obs_mode,
            psi=psi,
            distractors=env_meta.get("distractors", 0),
            table_texture=env_meta.get("table_texture", "default"),
            max_steps=env_meta.get("max_steps"),
            layout=env_meta.get("layout", "box"),
            start_spread_m=env_meta.get("start_spread_m", 0.0),  # replay: unused
        )
        _ENVS[key] = TabletopEnv(cfg)
    return _ENVS[key]


def render_episode(
    root: str, episode_id: str, psis: list[dict[str, Any]], image_size: int, modes: tuple[str, ...]
) -> int:
    """Render the views ``psis`` of one episode and write each atomically; returns frames."""
    store = EpisodeStore(root)
    meta = store.meta(episode_id)
    env_meta = meta.get("env") or {"task": meta["task"]}
    morph = Morphology(**env_meta.get("morphology", {}))
    configs = [SystemConfig.from_dict(p) for p in psis]
    env = _env_for(env_meta, image_size, "rgb", SystemConfig(morphology=morph))
    states = open_array(store.episode_dir(episode_id) / "states")[...]
    out: dict[str, list[np.ndarray]] = {m: [] for m in modes}
    for state in states:
        env.set_state(state)
        for m in modes:
            out[m].append(env.render_views(configs, m))  # [V, H, W, 3] or [V, K, 2]
    stacked = {m: np.stack(v, axis=1) for m, v in out.items()}  # [V, L, ...]
    for v, psi in enumerate(configs):
        store.write_view(
            episode_id,
            psi.to_dict(),
            psi.key,
            images=stacked["rgb"][v] if "rgb" in stacked else None,
            keypoints=stacked["keypoints"][v] if "keypoints" in stacked else None,
        )
    return len(states) * len(configs)


def _render_job(args: tuple) -> int:
    return render_episode(*args)


def _run_jobs(fn, jobs: list[tuple], weights: list[int], workers: int, desc: str, unit: str):
    """Run ``fn(job)`` for every job, in ``workers`` spawned processes; tqdm over weights."""
    n = _n_workers(workers, len(jobs))
    with tqdm(total=sum(weights), desc=desc, unit=unit, smoothing=0.1) as bar:
        if n == 1:
            for job in jobs:
                bar.update(fn(job))
            return
        with mp.get_context("spawn").Pool(n) as pool:
            for done in pool.imap_unordered(fn, jobs):
                bar.update(done)


def render(cfg: RenderConfig) -> int:
    """Replay states and render the missing views of every episode (resumes)."""
    store = EpisodeStore(cfg.path)
    remove_stale_tmp(store.root)
    if cfg.modes not in MODES:
        raise ValueError(f"modes {cfg.modes!r}: use one of {sorted(MODES)}")
    cams = _cameras(cfg.azimuths, cfg.elevation_deg, cfg.distance, cfg.fovy_deg)
    tasks = None if cfg.tasks is None else {t.strip() for t in cfg.tasks.split(",")}
    jobs, weights, done_views = [], [], 0
    for eid in store.episode_ids():
        meta = store.meta(eid)
        if tasks is not None and meta["task"] not in tasks:
            continue
        morph = Morphology(**(meta.get("env") or {}).get("morphology", {}))
        psis = [SystemConfig(camera=c, morphology=morph) for c in cams]
        missing = [p.to_dict() for p in psis if not store.has_view(eid, p.key)]
        done_views += len(psis) - len(missing)
        if missing:
            jobs.append((str(store.root), eid, missing, cfg.image_size, MODES[cfg.modes]))
            weights.append(meta["length"] * len(missing))
    print(
        f"render: {len(cams)} cameras; {done_views} episode-views already done, "
        f"{sum(len(j[2]) for j in jobs)} to render ({sum(weights)} frames per mode)"
    )
    if jobs:
        _run_jobs(_render_job, jobs, weights, cfg.workers, "render", "view-frame")
    return sum(weights)


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """Record random-probing clip pools per camera configuration.

    A pool spans several scenes (a pool from one scene shows one object layout per view,
    which a model could memorise instead of the geometry), laid out as the dataset's demos
    (``meta["env"]``: layout), each probed from the home pose as at evaluation.
    """

    path: str
    azimuths: str = "train"
    strategy: Literal["random", "xy", "z", "r"] = "random"
    n_probes: int = 20  # clips per configuration, over n_probes / probes_per_scene scenes
    probes_per_scene: int = 20  # clips from one reset (seed + i) before the next scene
    clip_steps: int = 5
    task: str | None = None  # scene to probe in (default: the dataset's first task)
    seed: int = 0
    elevation_deg: float = CameraConfig.elevation_deg
    distance: float = CameraConfig.distance
    fovy_deg: float = CameraConfig.fovy_deg
    link_scale: float = 1.0
    spacer_m: float = 0.0
    image_size: int = 96
    modes: Literal["both", "rgb", "keypoints"] = "both"
    workers: int = 0


def probe_view(
    root: str, psi_dict: dict[str, Any], cfg: ProbeConfig, env_meta: dict[str, Any]
) -> int:
    """Probe under one configuration and store its pool (all requested obs modes).

    env_meta: the scene's settings (task, layout, start spread...), as an episode's
    ``meta["env"]``, so the probes see the scenes the demos were recorded in.
    """
    from icwm.data.clips import clips_from_probe_results
    from icwm.envs.probing import run_probe

    if cfg.probes_per_scene < 1:
        raise ValueError(f"probes_per_scene must be >= 1, got {cfg.probes_per_scene}")
    psi = SystemConfig.from_dict(psi_dict)
    counts = [cfg.probes_per_scene] * (cfg.n_probes // cfg.probes_per_scene)
    if cfg.n_probes % cfg.probes_per_scene:
        counts.append(cfg.n_probes % cfg.probes_per_scene)
    pools = {}
    for mode in MODES[cfg.modes]:  # same seeds per mode: the same motions, rendered twice
        env = _env_for(env_meta, cfg.image_size, mode, psi)
        results = []
        for scene, n in enumerate(counts):
            env.reset(seed=cfg.seed + scene)
            rng = np.random.default_rng([cfg.seed, 7, scene])
            results += run_probe(
                env, n_probes=n, strategy=cfg.strategy, rng=rng, clip_steps=cfg.clip_steps
            )
        pools[mode] = clips_from_probe_results(results, psi, mode)
    EpisodeStore(root).write_probes(
        cfg.strategy, psi.key, pools, task=env_meta["task"], seed=cfg.seed
    )
    return cfg.n_probes


def _probe_job(args: tuple) -> int:
    return probe_view(*args)


def probe(cfg: ProbeConfig) -> int:
    """Record a probe pool for every configuration that lacks one (resumes)."""
    store = EpisodeStore(cfg.path)
    remove_stale_tmp(store.root)
    ids = store.episode_ids()
    if cfg.task is None and not ids:
        raise ValueError(f"{cfg.path} has no episodes: pass --task to choose the scene")
    # The demos' scene settings (layout, start spread), unless another task is asked for.
    first = store.meta(ids[0]) if ids else {}
    env_meta = dict(first.get("env") or {"task": first.get("task")})
    env_meta.pop("morphology", None)  # the probed psi's morphology is cfg's
    env_meta.pop("start_spread_m", None)  # probing starts from home, as at evaluation
    if cfg.task is not None and cfg.task != env_meta.get("task"):
        env_meta = {"task": cfg.task}
    task = env_meta["task"]
    morph = Morphology(link_scale=cfg.link_scale, spacer_m=cfg.spacer_m)
    cams = _cameras(cfg.azimuths, cfg.elevation_deg, cfg.distance, cfg.fovy_deg)
    psis = [SystemConfig(camera=c, morphology=morph) for c in cams]
    have = set(store.probe_keys(cfg.strategy))
    jobs = [(str(store.root), p.to_dict(), cfg, env_meta) for p in psis if p.key not in have]
    print(
        f"probe: {cfg.strategy} x {cfg.n_probes} in {task}; {len(psis) - len(jobs)} of "
        f"{len(psis)} pools already done"
    )
    if jobs:
        _run_jobs(_probe_job, jobs, [cfg.n_probes] * len(jobs), cfg.workers, "probe", "clip")
    return len(jobs)
