"""Configs of ``icwm eval`` and ``icwm report`` (frozen dataclasses; tyro makes the flags)."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

import tyro

from icwm.envs.probe_targets import PROBE_STRATEGIES, ProbeStrategy
from icwm.envs.psi import check_view_fields
from icwm.errors import UserError, check_choice, check_min
from icwm.eval.backend import TabletopBackend
from icwm.eval.backend_choice import BackendConfig, normalize_backend
from icwm.hashing import hashed_as, hashed_if_set, not_hashed
from icwm.policy.base import (
    DEFAULT_GEOMETRY,
    GEOMETRY_CLIPS,
    GEOMETRY_READS,
    RAY_SOURCES,
    AblationMode,
    ContextSampling,
    GeometryClips,
    GeometryReads,
    RaySource,
)
from icwm.types import ABLATIONS, OBS_MODES, Ablation, ObsMode

STRATEGIES = PROBE_STRATEGIES  # (the one list: icwm.envs.probe_targets)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation: every task of ``suite`` x every viewpoint of ``azimuths``
    x ``episodes`` fixed initial states; one JSON line per episode in ``out``."""

    # training run dir (icwm.train.checkpoint); unused for --policy expert
    checkpoint: str = not_hashed("")
    policy: Literal["model", "expert"] = "model"  # expert: the scripted expert (harness check)
    # suite name, task name, or a comma list (icwm.envs.tasks); "": the checkpoint's tasks
    suite: str = ""
    azimuths: str = "all"  # train | heldout | all | comma list of degrees like "45,135"
    elevation_deg: float | None = None  # None: the checkpoint's training camera elevation
    # None: the checkpoint's orbit radius (metres); hashed by its name before 2026-12-16
    distance: float | None = hashed_as("camera_distance", None)
    fovy_deg: float | None = None  # None: the checkpoint's field of view
    episodes: int = 10  # per task and viewpoint, from the task's fixed initial states
    first_episode: int = 0  # index of the first initial state (to split a run)
    seed: int = 7  # policy-side randomness (probing targets, clip sampling)
    max_steps: int = 0  # 0: the task family's limit
    wait_steps: int = 0  # no-op steps after reset before the policy acts
    # Actions of each predicted chunk executed before replanning; 0: the whole chunk;
    # None: what the checkpoint's experiment evaluated with (else 0).
    execute_steps: int | None = None
    ablation: Ablation = "none"  # context ablation (icwm.models.ablations)
    # no_actions / no_images: left out of the prompt (omit; Qwen, the paper) or zeroed
    # (zero); auto: omit where the model can (Qwen), else zero (the small backbone)
    ablation_mode: AblationMode = "auto"
    strategy: ProbeStrategy = "random"  # probing strategy (icwm.envs.probe_targets)
    # probing actions per episode (the pool the context is drawn from); None: the
    # checkpoint's experiment's (else 20)
    n_probes: int | None = None
    n_context: int | None = None  # clips in context; None: what the model was trained with
    context_sampling: ContextSampling = "per_step"  # paper: per step
    # ray_estimate checkpoints: "truth" reads the true camera's rays in place of the
    # estimate (the identification upper bound; a diagnostic that reveals psi: label it)
    ray_source: RaySource = hashed_if_set("estimate")
    # ray_source="truth" only: the rays given are those of the true camera turned by this
    # many degrees of azimuth, to measure what an identification error of that size costs
    ray_truth_azimuth_error_deg: float = hashed_if_set(0.0)
    # ray_source="clips_geometry" only: the TCP detector (`icwm train tcp-detector`) whose
    # points in the clips give the camera (icwm.models.clip_geometry)
    tcp_detector: str = hashed_if_set("")
    # ray_source="clips_geometry" only: what the clips' geometry replaces in the estimate
    # (azimuth; view: and elevation; camera: and distance) and from which clips (the step's
    # drawn N, or the episode's whole pool)
    geometry_reads: GeometryReads = hashed_if_set("azimuth")
    geometry_clips: GeometryClips = hashed_if_set("drawn")
    # ray_source="clips_geometry" only: > 0 reads the clips a second time without those
    # whose motion misses the first reading's by more than this many times the median
    # clip's (icwm.models.clip_geometry.orbit_view_from_clips); 0: one reading
    geometry_outliers: float = hashed_if_set(0.0)
    obs_mode: Literal["", ObsMode] = ""  # "": the checkpoint's (expert default keypoints)
    image_size: int = 0  # 0: the checkpoint's (expert default 64)
    label: str = ""  # model name in the tables; "": the checkpoint's variant (or "expert")
    out: str = not_hashed("runs/eval/results.jsonl")  # appended to; an existing file resumes
    workers: int = not_hashed(0)  # worker processes; 0: all cores; 1: in this process (debugging)
    threads_per_worker: int = not_hashed(1)  # torch threads per worker (workers x threads = cores)
    mp_context: Literal["spawn", "forkserver"] = "spawn"  # EGL does not survive fork
    gif_episodes: int = not_hashed(0)  # record this many episodes per task x viewpoint as GIFs
    # What makes the tasks and envs: a backend config (icwm.eval.backend_choice), shown as
    # subcommands: backend:tabletop (default: the checkpoint's layout), backend:perturbed,
    # backend:libero, backend:plugin
    backend: BackendConfig = TabletopBackend()
    # Deprecated (one release): a "module:Class" string; converted into ``backend``
    backend_spec: Annotated[str, tyro.conf.arg(aliases=("--backend",))] = not_hashed("")
    # Evaluate under settings that differ from the checkpoint's training conditions
    # (icwm.eval.conditions); without it such a setting is an error naming both values.
    allow_overrides: bool = not_hashed(False)
    # local: a process pool on this machine; ray: one Ray task per episode (extra [ray]).
    executor: Literal["local", "ray"] = "local"
    ray_address: str = ""  # "": start a local Ray (workers CPUs); "auto": join a cluster
    ray_cpus_per_episode: float = 1.0  # Ray resources each episode task asks for
    ray_gpus_per_episode: float = 0.0  # > 0: the policy runs on that share of a GPU

    def __post_init__(self) -> None:
        object.__setattr__(self, "backend", normalize_backend(self.backend, self.backend_spec))
        object.__setattr__(self, "backend_spec", "")  # converted: replace() must not redo it
        if self.ablation not in ABLATIONS:
            raise UserError(f"unknown ablation {self.ablation!r}; valid: {', '.join(ABLATIONS)}")
        if self.strategy not in STRATEGIES:
            raise UserError(
                f"unknown probing strategy {self.strategy!r}; valid: {', '.join(STRATEGIES)}"
            )
        if self.policy == "model" and not self.checkpoint:
            raise UserError("--checkpoint RUN_DIR is required (or use --policy expert)")
        if self.episodes < 1 or self.first_episode < 0:
            raise UserError(
                f"need episodes >= 1 and first_episode >= 0, got {self.episodes}, "
                f"{self.first_episode}"
            )
        if self.execute_steps is not None and self.execute_steps < 0:
            raise UserError(
                f"execute_steps must be >= 0 (0: whole chunk), got {self.execute_steps}"
            )
        if self.n_probes is not None and self.n_probes < 1:
            raise UserError(f"n_probes must be >= 1, got {self.n_probes}")
        if self.ray_cpus_per_episode <= 0 or self.ray_gpus_per_episode < 0:
            raise UserError("need ray_cpus_per_episode > 0 and ray_gpus_per_episode >= 0")
        if self.workers < 0 or self.threads_per_worker < 1:
            raise UserError(
                f"workers must be >= 0 and threads_per_worker >= 1, got {self.workers}, "
                f"{self.threads_per_worker}"
            )
        # image_size: the backend's limits apply (the tabletop's [64, 224], LIBERO's own)
        check_view_fields(
            "EvalConfig", self.azimuths, self.elevation_deg, self.distance, self.fovy_deg
        )
        for name in ("max_steps", "wait_steps", "seed", "gif_episodes", "image_size"):
            check_min("EvalConfig", name, getattr(self, name), 0)
        if self.n_context is not None:
            check_min("EvalConfig", "n_context", self.n_context, 0)
        check_choice("EvalConfig", "obs_mode", self.obs_mode, ("", *OBS_MODES))
        check_choice("EvalConfig", "ray_source", self.ray_source, RAY_SOURCES)
        if (self.ray_source == "clips_geometry") != bool(self.tcp_detector):
            raise UserError(
                "EvalConfig: ray_source='clips_geometry' and tcp_detector go together (got "
                f"ray_source={self.ray_source!r}, tcp_detector={self.tcp_detector!r})"
            )
        check_choice("EvalConfig", "geometry_reads", self.geometry_reads, GEOMETRY_READS)
        check_choice("EvalConfig", "geometry_clips", self.geometry_clips, GEOMETRY_CLIPS)
        check_min("EvalConfig", "geometry_outliers", self.geometry_outliers, 0)
        non_default = (self.geometry_reads, self.geometry_clips) != DEFAULT_GEOMETRY
        if (non_default or self.geometry_outliers) and self.ray_source != "clips_geometry":
            raise UserError(
                "EvalConfig: geometry_reads / geometry_clips / geometry_outliers need "
                f"ray_source='clips_geometry' (got ray_source={self.ray_source!r})"
            )
        if self.ray_truth_azimuth_error_deg and self.ray_source != "truth":
            raise UserError(
                "ray_truth_azimuth_error_deg turns the true camera's rays, so it needs "
                f"ray_source='truth' (got ray_source={self.ray_source!r})"
            )


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """Tables (Markdown, CSV) and figures (PNG) from one or more results files."""

    results: tuple[str, ...] = ("runs/eval/results.jsonl",)  # JSONL files from icwm eval
    out_dir: str = "runs/report"  # report.md, results.csv, figures/*.png go here
    figures: bool = True
    title: str = "icwm evaluation report"
    # Two model labels A B: adds "A - B" per split, with a bootstrap interval over the
    # scenes both met and over their training runs (a run: one checkpoint folder name).
    compare: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.compare and len(self.compare) != 2:
            raise UserError(
                f"compare takes two model labels (A B: A's rate minus B's), got "
                f"{len(self.compare)}: {' '.join(self.compare)}"
            )
