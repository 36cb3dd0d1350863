"""The evaluation harness: tasks x viewpoints x episodes, resumable, in worker processes.

The main process owns the results file (the only writer, so lines never interleave):
it reads what is done, hands the remaining EpisodeSpecs to a process pool, and appends
each outcome as it arrives. Workers build the env backend and the policy once, keep the
last env (consecutive specs usually share task and viewpoint) and return plain records.
Workers receive the EvalConfig, whose ``backend`` is a frozen config that builds the envs
(``icwm.eval.backend``), never a name to import.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing as mp
import os
from pathlib import Path
from typing import Any

from tqdm import tqdm

from icwm.envs.psi import CameraConfig, SystemConfig, camera_rig
from icwm.errors import UserError
from icwm.eval.backend_choice import build_backend
from icwm.eval.conditions import record_conditions, resolve_conditions
from icwm.eval.config import EvalConfig
from icwm.eval.results import EpisodeRecord, ResultStore, episode_key
from icwm.eval.rollout import EpisodeOutcome, EpisodeSpec, RolloutOptions, run_episode
from icwm.io import atomic_path


def load_backend(backend):
    """A backend config (``EvalConfig.backend``; deprecated: a ``module:Class`` string) ->
    the object that makes tasks and envs (``icwm.eval.backend``)."""
    return build_backend(backend)


def build_policy(cfg: EvalConfig, backend, device: str = "cpu"):
    if cfg.policy == "expert":
        from icwm.policy.expert import ExpertPolicy

        return ExpertPolicy(expert_factory=backend.expert_for)
    from icwm.policy.loading import load_policy

    return load_policy(
        cfg.checkpoint,
        n_context=cfg.n_context,
        context_sampling=cfg.context_sampling,
        ablation=cfg.ablation,
        device=device,
        ablation_mode=cfg.ablation_mode,
        ray_source=cfg.ray_source,
        ray_truth_azimuth_error_deg=cfg.ray_truth_azimuth_error_deg,
        tcp_detector=cfg.tcp_detector or None,
        geometry_reads=cfg.geometry_reads,
        geometry_clips=cfg.geometry_clips,
        geometry_outliers=cfg.geometry_outliers,
    )


@dataclasses.dataclass(frozen=True)
class RunInfo:
    """What every record of this run shares (from the policy's metadata)."""

    model: str
    variant: str
    n_context: int
    obs_mode: str
    image_size: int
    camera: dict[str, Any]


def run_info(cfg: EvalConfig, policy) -> RunInfo:
    meta = policy.metadata()
    variant = str(meta.get("variant", cfg.policy))
    # the true-rays diagnostic is not the policy: its rows get their own name
    default_label = variant
    if cfg.ray_source == "truth":
        err = cfg.ray_truth_azimuth_error_deg
        default_label = f"{variant}_true_rays" + (f"_az{err:+g}" if err else "")
    elif cfg.ray_source == "clips_geometry":
        default_label = f"{variant}_clips_geometry"
        if cfg.geometry_reads != "azimuth":
            default_label += f"_{cfg.geometry_reads}"
        if cfg.geometry_clips != "drawn":
            default_label += f"_{cfg.geometry_clips}"
        if cfg.geometry_outliers:
            default_label += f"_outliers{cfg.geometry_outliers:g}"
    return RunInfo(
        model=cfg.label or default_label,
        variant=variant,
        n_context=int(meta.get("n_context", 0)),
        obs_mode=cfg.obs_mode or str(meta.get("obs_mode", "keypoints")),
        image_size=cfg.image_size or int(meta.get("image_size", 64)),
        camera=dict(meta.get("camera", {})),
    )


def episode_specs(cfg: EvalConfig, info: RunInfo, backend) -> list[EpisodeSpec]:
    camera = dict(info.camera)
    if "lookat" in camera:
        camera["lookat"] = tuple(camera["lookat"])
    for field, value in (
        ("elevation_deg", cfg.elevation_deg),
        ("distance", cfg.distance),
        ("fovy_deg", cfg.fovy_deg),
    ):
        if value is not None:
            camera[field] = value
    base = SystemConfig(camera=CameraConfig(**camera))
    specs = []
    for task in backend.tasks(cfg.suite):
        n_avail = backend.n_init_states(task)
        if cfg.first_episode + cfg.episodes > n_avail:
            raise UserError(
                f"task {task!r} has {n_avail} fixed initial states; asked for episodes "
                f"{cfg.first_episode}..{cfg.first_episode + cfg.episodes - 1}"
            )
        max_steps = cfg.max_steps or backend.max_steps(task)
        for psi in camera_rig(cfg.azimuths, base):
            for ep in range(cfg.first_episode, cfg.first_episode + cfg.episodes):
                specs.append(EpisodeSpec(cfg.suite, task, psi.to_dict(), ep, cfg.seed, max_steps))
    return specs


def spec_key(cfg: EvalConfig, info: RunInfo, spec: EpisodeSpec) -> tuple:
    return episode_key(
        info.model, cfg.ablation, cfg.strategy, spec.task, spec.system.key, spec.episode
    )


class _Worker:
    """Per-process state: backend, policy, the current env."""

    def __init__(self, cfg: EvalConfig, info: RunInfo, policy=None) -> None:
        self.cfg, self.info = cfg, info
        self.backend = load_backend(cfg.backend)
        self.policy = policy if policy is not None else build_policy(cfg, self.backend)
        self.env_key: tuple | None = None
        self.env = None
        self.opts = RolloutOptions(
            cfg.ablation, cfg.strategy, cfg.n_probes, cfg.wait_steps, cfg.execute_steps
        )

    def _env(self, spec: EpisodeSpec):
        key = (spec.task, spec.system.key)
        if key != self.env_key:
            if self.env is not None and hasattr(self.env, "close"):
                self.env.close()
            self.env = None  # a failed construction must not leave the old env behind
            self.env = self.backend.make_env(
                spec.task, spec.system, self.info.obs_mode, self.info.image_size
            )
            self.env_key = key
        return self.env

    def run(self, spec: EpisodeSpec) -> EpisodeRecord:
        record_gif = spec.episode - self.cfg.first_episode < self.cfg.gif_episodes
        try:
            env = self._env(spec)
            outcome = run_episode(
                env, self.policy, spec, self.backend.instruction(spec.task),
                self.backend.init_state(spec.task, spec.episode), self.opts,
                frame_fn=self.backend.frame if record_gif else None,
            )  # fmt: skip
        except Exception as e:  # env construction failed: still one failed record
            outcome = EpisodeOutcome(False, 0, 0, 0.0, f"{type(e).__name__}: {e}")
            self.env_key = None
        if record_gif and outcome.frames:
            save_gif(outcome.frames, gif_path(self.cfg, self.info, spec))
        return _record(self.cfg, self.info, spec, outcome)


def _record(cfg: EvalConfig, info: RunInfo, spec: EpisodeSpec, outcome: EpisodeOutcome):
    """The one place an ``EpisodeRecord`` is built (finished and crashed episodes)."""
    return EpisodeRecord(
        model=info.model, suite=spec.suite, task=spec.task,
        azimuth_deg=spec.system.camera.azimuth_deg, psi_key=spec.system.key, psi=spec.psi,
        episode=spec.episode, seed=spec.seed, success=outcome.success, steps=outcome.steps,
        decode_failures=outcome.decode_failures, ablation=cfg.ablation,
        strategy=cfg.strategy, n_context=info.n_context, variant=info.variant,
        checkpoint=cfg.checkpoint, wall_s=round(outcome.wall_s, 4), error=outcome.error,
    )  # fmt: skip


def gif_path(cfg: EvalConfig, info: RunInfo, spec: EpisodeSpec) -> Path:
    name = f"{spec.task}_az{spec.system.camera.azimuth_deg:g}_ep{spec.episode}.gif"
    return Path(cfg.out).parent / "gifs" / f"{info.model}_{cfg.ablation}_{cfg.strategy}" / name


def save_gif(frames, path: Path, fps: int = 10) -> Path:
    import imageio.v2 as imageio

    with atomic_path(path) as tmp:
        imageio.mimsave(tmp, frames, format="GIF", duration=1000 / fps, loop=0)
    return path


_WORKER: _Worker | None = None


def _init_worker(cfg: EvalConfig, info: RunInfo) -> None:
    global _WORKER
    if cfg.policy == "model":  # the expert needs no torch: skip its import cost
        import torch

        torch.set_num_threads(cfg.threads_per_worker)
    _WORKER = _Worker(cfg, info)


def _run_in_worker(spec: EpisodeSpec) -> EpisodeRecord:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(spec)


def _crash_record(cfg: EvalConfig, info: RunInfo, spec: EpisodeSpec, why: str) -> EpisodeRecord:
    return _record(cfg, info, spec, EpisodeOutcome(False, 0, 0, 0.0, why))


def _run_batch(cfg, info, specs, n_workers, on_record) -> list[EpisodeSpec]:
    """Run ``specs`` with at most ``n_workers`` in flight. If a worker process dies the
    pool is unusable: return the specs that were in flight (one of them killed it) plus
    the ones not yet started, for the caller to retry."""
    ctx = mp.get_context(cfg.mp_context)
    queue = list(reversed(specs))
    with cf.ProcessPoolExecutor(n_workers, ctx, _init_worker, (cfg, info)) as pool:
        in_flight: dict[cf.Future, EpisodeSpec] = {}
        while queue or in_flight:
            while queue and len(in_flight) < n_workers:
                try:
                    in_flight[pool.submit(_run_in_worker, queue[-1])] = queue[-1]
                except cf.process.BrokenProcessPool:  # broke since the last wait
                    return list(in_flight.values()) + list(reversed(queue))
                queue.pop()
            finished, _ = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
            broken = False
            for fut in finished:
                spec = in_flight.pop(fut)
                try:
                    on_record(fut.result())
                except cf.process.BrokenProcessPool:
                    broken = True
                    in_flight[fut] = spec  # keep it with the other suspects
            if broken:
                return list(in_flight.values()) + list(reversed(queue))
    return []


def _run_pool(cfg, info, todo, n_workers, on_record) -> None:
    """A dying worker (segfault, OOM kill) breaks the whole pool. The specs that were in
    flight are then re-run one per fresh process, so the one that kills its process is
    found and recorded as failed while the others get their real result."""
    remaining = list(todo)
    while remaining:
        left = _run_batch(cfg, info, remaining, n_workers, on_record)
        suspects, remaining = left[:n_workers], left[n_workers:]
        for spec in suspects:
            if _run_batch(cfg, info, [spec], 1, on_record):
                on_record(
                    _crash_record(
                        cfg,
                        info,
                        spec,
                        "worker process died (exit without "
                        "a Python error: segfault or out of memory?)",
                    )
                )


def check_resume(cfg: EvalConfig, info: RunInfo, prior: list[EpisodeRecord], path) -> None:
    """Refuse to add to episodes recorded with another checkpoint, seed or context size
    (their keys match, so a resume would silently keep the old results)."""
    now = {"checkpoint": cfg.checkpoint, "seed": cfg.seed, "n_context": info.n_context}
    same = {"checkpoint": lambda a, b: a == b or Path(a).resolve() == Path(b).resolve()}
    diff = {
        (f, getattr(r, f), v)
        for r in prior
        for f, v in now.items()
        if not same.get(f, lambda a, b: a == b)(getattr(r, f), v)
    }
    if diff:
        fields = ", ".join(f"{f}: {old!r} -> {new!r}" for f, old, new in sorted(diff, key=str))
        raise UserError(
            f"{path} already holds {info.model!r} episodes made with other settings ({fields};"
            " recorded -> now): use another --out or --label"
        )


def run_evaluation(cfg: EvalConfig, show_progress: bool = True, policy=None) -> Path:
    """Evaluate, appending to ``cfg.out`` and skipping episodes already there. Returns the
    results path. ``policy``: an already built Policy to run in this process (instead of
    building one from cfg.checkpoint / cfg.policy; forces workers=1)."""
    cfg, resolved = resolve_conditions(cfg, in_memory=policy is not None)
    if show_progress:
        tqdm.write(f"{cfg.label or cfg.checkpoint or cfg.policy}: {resolved.describe()}")
    store = ResultStore(cfg.out)
    record_conditions(store.path, cfg.label or cfg.checkpoint or cfg.policy, resolved)
    if store.repair():
        tqdm.write(f"{store.path}: dropped a half-written last line (interrupted run)")
    backend = load_backend(cfg.backend)
    if policy is not None:
        if cfg.executor != "local":
            raise ValueError("an in-memory policy runs in this process: use executor 'local'")
        cfg = dataclasses.replace(cfg, workers=1)
    else:
        policy = build_policy(cfg, backend)
    info = run_info(cfg, policy)
    specs = episode_specs(cfg, info, backend)
    records = store.records()
    done = {r.key for r in records}
    mine = {spec_key(cfg, info, s) for s in specs}
    todo = [s for s in specs if spec_key(cfg, info, s) not in done]
    prior = [r for r in records if r.key in mine]
    check_resume(cfg, info, prior, store.path)
    n_ok = sum(r.success for r in prior)
    bar = tqdm(
        total=len(specs), initial=len(prior), desc=f"eval {info.model}", unit="ep",
        disable=not show_progress, dynamic_ncols=True,
    )  # fmt: skip

    def on_record(record: EpisodeRecord) -> None:
        nonlocal n_ok
        store.append(record)
        n_ok += record.success
        bar.update(1)
        n_done = bar.n
        bar.set_postfix_str(f"success {n_ok}/{n_done} ({100 * n_ok / max(1, n_done):.1f}%)")

    n_workers = cfg.workers or os.cpu_count() or 1
    try:
        if todo and cfg.executor == "ray":
            from icwm.eval.ray_executor import run_ray

            del policy  # Ray workers load their own
            run_ray(cfg, info, todo, on_record)
        elif todo and min(n_workers, len(todo)) == 1:
            worker = _Worker(cfg, info, policy)
            for spec in todo:
                on_record(worker.run(spec))
        elif todo:
            del policy  # workers load their own
            _run_pool(cfg, info, todo, min(n_workers, len(todo)), on_record)
    finally:
        bar.close()
    return store.path
