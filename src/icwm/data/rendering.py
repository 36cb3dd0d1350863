"""``icwm data render`` and ``icwm data probe``: the image-producing jobs.

Rendering replays the recorded *states* (not the actions) with ``env.set_state`` and
renders every camera of the rig for each state in one call, so every view shows exactly
the same trajectory. Work is split by episode over worker processes (each builds its own
env; 'spawn' because GL contexts do not survive fork); each (episode, view) is written
atomically, so a rerun renders only what is missing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import shutil
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from icwm.data.settings import check_settings, record_settings
from icwm.data.store import EpisodeStore, open_array, remove_stale_tmp
from icwm.envs.probe_targets import ProbeStrategy
from icwm.envs.psi import CameraConfig, Morphology, SystemConfig, camera_rig, check_view_fields
from icwm.errors import UserError, check_choice, check_min
from icwm.hashing import not_hashed
from icwm.types import ClipPool

MODES = {"both": ("rgb", "keypoints"), "rgb": ("rgb",), "keypoints": ("keypoints",)}


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Replay recorded demos and render every step from a rig of cameras."""

    path: str = not_hashed()
    azimuths: str = "train"  # split ("train", "heldout", "all") or degrees "45,135"
    elevation_deg: float = CameraConfig.elevation_deg
    distance: float = CameraConfig.distance
    fovy_deg: float = CameraConfig.fovy_deg
    image_size: int = 96
    modes: Literal["both", "rgb", "keypoints"] = "both"
    workers: int = not_hashed(0)  # processes; 0: one per CPU core
    tasks: str | None = None  # only episodes of these tasks (comma list); None: all
    # Only every ``episode_stride``-th episode (store order), starting at ``episode_offset``:
    # several camera settings then split the demos between them instead of each costing a
    # full replay (the pipeline's ``data.camera_settings``).
    episode_stride: int = 1
    episode_offset: int = 0
    # Delete every rendered view first (and the recorded image size and modes). Without
    # it a rerun renders only missing views and is refused if those settings differ.
    overwrite: bool = False

    def __post_init__(self) -> None:
        check_view_fields(
            "RenderConfig", self.azimuths, self.elevation_deg, self.distance, self.fovy_deg,
            self.image_size,
        )  # fmt: skip
        check_choice("RenderConfig", "modes", self.modes, MODES)
        check_min("RenderConfig", "workers", self.workers, 0)
        if self.episode_stride < 1 or not 0 <= self.episode_offset < self.episode_stride:
            raise UserError(
                f"RenderConfig: need episode_stride >= 1 and 0 <= episode_offset < "
                f"episode_stride, got {self.episode_stride}, {self.episode_offset}"
            )


def _cameras(azimuths: str, elevation: float, distance: float, fovy: float) -> list[CameraConfig]:
    base = SystemConfig(
        camera=CameraConfig(elevation_deg=elevation, distance=distance, fovy_deg=fovy)
    )
    return [p.camera for p in camera_rig(azimuths, base)]


def _n_workers(requested: int, n_jobs: int) -> int:
    return max(1, min(requested or os.cpu_count() or 1, n_jobs))


_ENVS: dict[str, Any] = {}  # per-process env cache, keyed by the env's JSON description


def _env_for(env_meta: dict[str, Any], image_size: int, obs_mode: str, psi: SystemConfig):
    """An env able to replay an episode recorded with ``env_meta`` (cached): a TabletopEnv,
    or LIBERO's scene for episodes with ``env_meta["backend"] == "libero"``."""
    import json

    if env_meta.get("backend") == "libero":
        from icwm.data.libero import replay_env

        return replay_env(env_meta["task"], image_size, image_size)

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


def _run_jobs(
    fn, jobs: list[tuple], weights: list[int], workers: int, desc: str, unit: str,
    done: Callable[[Any], int] = int,
) -> list[Any]:  # fmt: skip
    """``[fn(job) for job in jobs]`` (in job order), in ``workers`` spawned processes; tqdm
    over weights, advanced by ``done(result)`` per finished job."""
    n = _n_workers(workers, len(jobs))
    results = []
    bar = tqdm(total=sum(weights), desc=desc, unit=unit, smoothing=0.1)
    with bar, contextlib.ExitStack() as stack:
        pool = stack.enter_context(mp.get_context("spawn").Pool(n)) if n > 1 else None
        for result in pool.imap(fn, jobs) if pool else map(fn, jobs):
            results.append(result)
            bar.update(done(result))
    return results


def render(cfg: RenderConfig) -> int:
    """Replay states and render the missing views of every episode (resumes)."""
    store = EpisodeStore(cfg.path)
    remove_stale_tmp(store.root)
    cams = _cameras(cfg.azimuths, cfg.elevation_deg, cfg.distance, cfg.fovy_deg)
    tasks = None if cfg.tasks is None else {t.strip() for t in cfg.tasks.split(",")}
    if tasks is not None:
        have = {store.meta(e)["task"] for e in store.episode_ids()}
        if not tasks & have:
            raise UserError(
                f"--tasks {cfg.tasks!r}: no episode of those tasks in {store.root}; it has "
                f"{', '.join(sorted(have)) or 'no episodes'}"
            )
    if cfg.overwrite:
        for eid in store.episode_ids():
            shutil.rmtree(store.episode_dir(eid) / "views", ignore_errors=True)
            (store.episode_dir(eid) / "views").mkdir()
        record_settings(store, "render", None)
    check_settings(store, "render", {"image_size": cfg.image_size, "modes": cfg.modes})
    jobs, weights, done_views = [], [], 0
    for eid in store.episode_ids()[cfg.episode_offset :: cfg.episode_stride]:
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

    The probes are simulated once per scene and every camera of the rig is rendered at the
    clip boundaries (as ``render`` does for the demos), so all views' pools show the same
    motions and a pool costs two renders a clip instead of a simulation each. A pool spans
    ``n_probes / probes_per_scene`` scenes (one scene shows one object layout per view,
    which a model can memorise), laid out as the dataset's demos (``meta["env"]``) and
    probed from the home pose, as at evaluation.
    """

    path: str = not_hashed()
    azimuths: str = "train"
    strategy: ProbeStrategy = "random"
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
    workers: int = not_hashed(0)
    overwrite: bool = False  # delete this strategy's pools first (see RenderConfig)
    # the dataset whose demos lay out the scene ("": ``path``'s own): pools recorded into a
    # side folder then match the dataset's (the pipeline's tcp_probes)
    scene_from: str = not_hashed("")

    def __post_init__(self) -> None:
        from icwm.envs.probing import PROBE_STRATEGIES
        from icwm.envs.tasks import get_task

        owner = "ProbeConfig"
        check_view_fields(
            owner, self.azimuths, self.elevation_deg, self.distance, self.fovy_deg,
            self.image_size,
        )  # fmt: skip
        check_choice(owner, "strategy", self.strategy, PROBE_STRATEGIES)
        check_choice(owner, "modes", self.modes, MODES)
        for name in ("n_probes", "probes_per_scene", "clip_steps"):
            check_min(owner, name, getattr(self, name), 1)
        check_min(owner, "seed", self.seed, 0)
        check_min(owner, "workers", self.workers, 0)
        if self.task is not None:
            get_task(self.task)
        Morphology(link_scale=self.link_scale, spacer_m=self.spacer_m)

    def settings(self, task: str) -> dict[str, Any]:
        """What shapes a pool beyond its key (the camera and morphology)."""
        names = ("n_probes", "probes_per_scene", "clip_steps", "seed", "image_size", "modes")
        return {"task": task, **{n: getattr(self, n) for n in names}}


def probe_scenes(
    psi_dicts: list[dict[str, Any]], cfg: ProbeConfig, env_meta: dict[str, Any],
    scenes: list[tuple[int, int]],
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], np.ndarray]:  # fmt: skip
    """Probe the scenes ``[(scene, n_clips)]`` once and render every camera at each clip's
    start and end -> ({mode: (start [V, M, ...], end [V, M, ...])}, actions [M, Kc, 7]).

    env_meta: the scene's settings (task, layout...), as an episode's ``meta["env"]``.
    """
    from icwm.envs.probing import run_probe

    configs = [SystemConfig.from_dict(p) for p in psi_dicts]
    # keypoints obs: stepping renders nothing; the rig is rendered at the boundaries only
    env = _env_for(
        env_meta, cfg.image_size, "keypoints", SystemConfig(morphology=configs[0].morphology)
    )
    modes = MODES[cfg.modes]
    starts: dict[str, list] = {m: [] for m in modes}
    ends: dict[str, list] = {m: [] for m in modes}
    actions = []
    for scene, n in scenes:
        env.reset(seed=cfg.seed + scene)
        rng = np.random.default_rng([cfg.seed, 7, scene])
        clips = run_probe(
            env, n_probes=n, strategy=cfg.strategy, rng=rng, clip_steps=cfg.clip_steps,
            snapshot=lambda e: {m: e.render_views(configs, m) for m in modes},
        )  # fmt: skip
        for start, a, end in clips:
            for m in modes:
                starts[m].append(start[m])
                ends[m].append(end[m])
            actions.append(a)
    views = {m: (np.stack(starts[m], axis=1), np.stack(ends[m], axis=1)) for m in modes}
    return views, np.stack(actions).astype(np.float32)


def probe_env_meta(store: EpisodeStore, task: str | None = None) -> dict[str, Any]:
    """The scene settings to probe in: the demos' (``meta["env"]``: layout...) from the
    home pose, as at evaluation; ``task`` another than the demos' gives its defaults."""
    ids = store.episode_ids()
    if task is None and not ids:
        raise UserError(f"{store.root} has no episodes: pass --task to choose the scene")
    first = store.meta(ids[0]) if ids else {}
    env_meta = dict(first.get("env") or {"task": first.get("task")})
    env_meta.pop("morphology", None)  # the probed psi's morphology is the config's
    env_meta.pop("start_spread_m", None)  # probing starts from home, as at evaluation
    if task is not None and task != env_meta.get("task"):
        env_meta = {"task": task}
    return env_meta


def probe_scene_list(n_probes: int, per_scene: int) -> list[tuple[int, int]]:
    """[(scene, clips)]: n_probes clips, per_scene per scene (the last one may have fewer)."""
    return [(i, min(per_scene, n_probes - i * per_scene)) for i in range(-(-n_probes // per_scene))]


def write_probe_pools(
    store: EpisodeStore, strategy: str, psis: list[SystemConfig],
    views: dict[str, tuple[np.ndarray, np.ndarray]], actions: np.ndarray, **meta: Any,
) -> None:  # fmt: skip
    """Store ``probe_scenes``' output as one pool per view (views: {mode: (start [V, M,
    ...], end [V, M, ...])} in the order of ``psis``) under ``strategy``."""
    for v, psi in enumerate(psis):
        pools = {m: ClipPool(s[v], actions, e[v], psi.to_dict()) for m, (s, e) in views.items()}
        store.write_probes(strategy, psi.key, pools, **meta)


def _probe_job(args: tuple) -> tuple:
    return probe_scenes(*args)


def probe(cfg: ProbeConfig) -> int:
    """Record a probe pool for every configuration that lacks one (resumes per pool)."""
    store = EpisodeStore(cfg.path)
    remove_stale_tmp(store.root)
    job = f"probe/{cfg.strategy}"
    if cfg.overwrite:
        shutil.rmtree(store.root / "probes" / cfg.strategy, ignore_errors=True)
        record_settings(store, job, None)
    env_meta = probe_env_meta(EpisodeStore(cfg.scene_from) if cfg.scene_from else store, cfg.task)
    task = env_meta["task"]
    check_settings(store, job, cfg.settings(task))
    morph = Morphology(link_scale=cfg.link_scale, spacer_m=cfg.spacer_m)
    cams = _cameras(cfg.azimuths, cfg.elevation_deg, cfg.distance, cfg.fovy_deg)
    psis = [SystemConfig(camera=c, morphology=morph) for c in cams]
    have = set(store.probe_keys(cfg.strategy))
    todo = [p for p in psis if p.key not in have]
    print(
        f"probe: {cfg.strategy} x {cfg.n_probes} in {task}; {len(psis) - len(todo)} of "
        f"{len(psis)} pools already done"
    )
    if not todo:
        return 0
    scenes = probe_scene_list(cfg.n_probes, cfg.probes_per_scene)
    n = _n_workers(cfg.workers, len(scenes))
    size = max(1, len(scenes) // (4 * n))  # contiguous chunks, in order: scene order kept
    chunks = [scenes[i : i + size] for i in range(0, len(scenes), size)]
    jobs = [([p.to_dict() for p in todo], cfg, env_meta, chunk) for chunk in chunks]
    weights = [sum(k for _, k in chunk) for chunk in chunks]
    parts = _run_jobs(_probe_job, jobs, weights, n, "probe", "clip", done=lambda p: len(p[1]))
    views = {
        m: tuple(np.concatenate([v[m][i] for v, _ in parts], axis=1) for i in (0, 1))
        for m in MODES[cfg.modes]
    }
    actions = np.concatenate([a for _, a in parts])
    write_probe_pools(store, cfg.strategy, todo, views, actions, task=task, seed=cfg.seed)
    return len(todo)
