"""The quickstart pipeline's config: one frozen value per stage group.

``PipelineConfig()`` *is* the ``cpu`` preset (what ``icwm quickstart`` runs with no flags);
the named presets are in ``icwm.pipeline.presets``. The stages hold the jobs' own configs
(``data.collect`` is ``icwm data collect``'s ``CollectConfig``, ``tokenizer`` is ``icwm
tokenizer fit``'s, ``train.run`` is ``icwm train``'s ``TrainConfig``, ``eval.harness``
is ``icwm eval``'s), so a setting has one name from the data to the evaluation; the
pipeline fills in only the paths and the values another stage owns (``SET_BY_PIPELINE``,
``icwm.pipeline.owned_fields``).
Every field that changes a result is part of its stage's hash; fields marked
``icwm.hashing.not_hashed`` (workers, out) are not.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro

from icwm.data.commands import CollectConfig
from icwm.data.dataset import DatasetConfig
from icwm.data.rendering import ProbeConfig, RenderConfig
from icwm.envs.psi import HELDOUT_AZIMUTHS, check_view_fields, resolve_azimuths
from icwm.errors import UserError, check_min
from icwm.eval.config import EvalConfig
from icwm.models.config import VARIANTS, ModelConfig, SmallBackboneConfig, Variant
from icwm.pipeline.owned_fields import check_set_by_pipeline
from icwm.policy.base import DEFAULT_GEOMETRY, GeometryClips, GeometryReads
from icwm.registry import deprecated
from icwm.tokenizers.commands import FitConfig
from icwm.train.config import TrainConfig
from icwm.types import CONTEXT_ABLATIONS as ABLATIONS
from icwm.types import ContextAblation

# Selectable variants; a preset's train.variants picks which run (default: the paper's three).
PAPER_VARIANTS: tuple[Variant, ...] = ("mv", "exp", "icwm")  # (VARIANTS: icwm.models.config)
# A camera setting of the training rig: (elevation_deg, distance, fovy_deg).
CameraSetting = tuple[float, float, float]
# A turned training camera keeps at least this many degrees from every held-out azimuth
# (data.azimuth_offsets): the protocol's held-out views stay views training never had.
MIN_HELDOUT_GAP_DEG = 5.0
# Camera axes a "configuration no training view had" moves (EvalConfig's field names;
# camera_distance: the old name of distance, accepted for one release).
ShiftAxis = Literal["elevation_deg", "distance", "fovy_deg", "camera_distance"]
# The path fields of the nested job configs: the pipeline sets them under --out.
PIPELINE = "(set by the pipeline)"


@dataclasses.dataclass(frozen=True)
class DataStage:
    """Expert demos (``collect``: ``icwm data collect``'s own config), their multi-view
    replay (``render``: ``icwm data render``'s) and, when training reads probe clips, the
    per-view probe pools (``probe``: ``icwm data probe``'s).

    Each value has one home: the training azimuths, image size, camera and worker count
    are ``render``'s and the probe pools and evaluation read them from there; the demos'
    layout is ``collect``'s and the evaluation's backend follows it. The fields in
    ``SET_BY_PIPELINE`` (paths, and values another stage owns) are filled in by the
    pipeline and must be left alone.

    Probe pools need many scenes: 400 clips per view from 20 scenes were memorised
    (keypoints, 2026-12-13: NLL 0.83 with those clips as context, 1.40 with fresh probes,
    above MV's 1.20); 2000 from 400 scenes were not (1.01 vs 1.02; false context 2.11;
    ``benchmarks/context_generalisation.py``).
    """

    # One task: reaching the red block from 8 views is what the oracle EXP learns within
    # a CPU budget (docs/quickstart.md); "reach" (4 tasks) needs the instruction too.
    tasks: str = "reach_red_block"  # suite, task or comma list (icwm.envs.tasks)
    # Demos (seeds 0..episodes-1 per task). Demos start the TCP up to start_spread_m from
    # home: 150 demos from home were memorised (train loss down, held-out NLL up); 1000
    # spread ones were not. layout: object placement (demos and evaluation).
    collect: CollectConfig = CollectConfig(out=PIPELINE, episodes=1000, start_spread_m=0.08)
    # The training azimuths (the paper's 8), the RGB side (the model and the evaluation
    # use the same), the third-person camera's nominal elevation, orbit radius and field
    # of view (training and evaluation) and the render / probe processes (0: one per core).
    render: RenderConfig = RenderConfig(path=PIPELINE, image_size=64)
    # Probe clips per training view (train.context_source=probes) and clips per scene.
    probe: ProbeConfig = ProbeConfig(path=PIPELINE, n_probes=2000, probes_per_scene=5)
    # Training cameras beyond one fixed setting: each (elevation_deg, distance, fovy_deg)
    # is rendered at every training azimuth, episode i at setting i % len (so the demos are
    # split between them, not replayed once per setting), each with its own probe pools.
    # Empty: only render's (elevation_deg, distance, fovy_deg). When given, that nominal
    # setting must be one of them (the seen-view evaluation uses it).
    camera_settings: tuple[CameraSetting, ...] = ()
    # Degrees each camera setting's rig is turned from the training azimuths (one per
    # setting, in camera_settings' order; empty: none), so training sees a spread of
    # azimuths inside the arcs between the paper's 8 instead of 8 exact ones. The nominal
    # setting's must be 0 (the seen-view evaluation is at the exact training azimuths), and
    # no turned camera may come within MIN_HELDOUT_GAP_DEG of a held-out azimuth.
    azimuth_offsets: tuple[float, ...] = ()
    # "libero": tasks are LIBERO's ("libero_object:0", "libero_spatial", ...); demos from
    # the scripted experts or libero_hdf5, evaluation by LiberoBackend (pipeline/libero.py).
    env: Literal["tabletop", "libero"] = "tabletop"
    libero_hdf5: str = ""  # glob of official LIBERO demo files; "": scripted experts


# FAST on the demos' action chunks (``icwm tokenizer fit``'s own config).
#
# unit, not FAST's quantile normalisation: the reach demos' rotation dims are +-0.002
# noise that quantiles stretch to [-1, 1], so every chunk carried ~7 mostly-noise tokens
# (vocab 512: 7.3 per chunk; unit: the noise rounds to 0). Scale 3 and a 64-id BPE give
# about one token per chunk (max abs reconstruction error 0.09 of the [-1, 1] range, which
# closed-loop replanning absorbs); measured on the cpu preset's demos, 2026-12-13:
# held-out token NLL 1.66 vs 3.75 (quantile, 512) and 1.85 (unit, 64, scale 10).
TOKENIZER = FitConfig(out=Path(PIPELINE), vocab_size=64, scale=3.0, normalize="unit")


# The runs' own config (``icwm train``'s ``TrainConfig``), its flags at the train level
# (``--train.steps``, ``--train.model.*``, ``--train.data.context-source``). The per-run
# fields (paths, seed, variant, image size, the dataset's views and clip shape) are the
# pipeline's: ``SET_BY_PIPELINE`` refuses a value given to one of them.
#
# The encoder is pretrained (TrainStage.encoder_pretrain_steps) and then frozen, so every
# frame's features are computed once and a step costs the transformer only: RGB exp at
# d_model 64, batch 128, 1500 steps reached 74/80 on the seen views (26% with the encoder
# trained along at d_model 128, batch 64, 800 steps). clip_bilinear: see ModelConfig.
# data.context_source probes: the paper trains on demo segments, but the reach demos are
# short (median 3 steps; 5% longer than a 5-step clip) and move unlike the random probes
# read at evaluation, so icwm trains on probe pools recorded like the evaluation's.
# context_pool_per_view (icwm only; the pipeline sets 0 for the other variants): measured
# at batch 64, N=5, 64 px on this CPU with the encoder training, an icwm step cost 6.5x an
# exp step with 0 (icwm.train.batches.SharedContextPool). ckpt_every is capped at steps.
# random_crop: with the frozen encoder the frames are then encoded every step.
TRAIN = TrainConfig(
    model=ModelConfig(
        obs_mode="rgb",
        small=SmallBackboneConfig(clip_layout="fused", d_model=64, n_layer=2, n_head=4,
                                  freeze_image_encoder=True, clip_bilinear=True),
    ),
    data=DatasetConfig(path=PIPELINE, context_source="probes", in_memory=True),
    tokenizer=PIPELINE, out=PIPELINE, encoder_init=PIPELINE, resume=True,
    steps=1000, batch_size=128, lr=2e-3, warmup_steps=100, ckpt_every=200,
)  # fmt: skip

# TrainStage's names from before it nested TrainConfig: read (and ``TrainStage.replace``d)
# as ``run.<name>``; context_source is ``run.data.context_source``.
_RUN_NAMES = ("steps", "batch_size", "lr", "warmup_steps", "mixed_precision", "num_workers",
              "ckpt_every", "random_crop", "context_pool_per_view", "model")  # fmt: skip


def _from_run(name: str) -> property:
    return property(lambda self: getattr(self.run, name), doc=f"``run.{name}``")


@dataclasses.dataclass(frozen=True)
class TrainStage:
    """mv, exp and icwm: the same backbone, data, steps and batch (only the variant and so
    the context differ). ``run`` is ``icwm train``'s own config, its flags at this level
    (``--train.steps``, ``--train.batch-size``, ``--train.model.*``, ...); each run gets it
    with the per-run fields filled in (``icwm.pipeline.steps.train_config``)."""

    run: Annotated[TrainConfig, tyro.conf.arg(name="")] = TRAIN
    variants: tuple[Variant, ...] = PAPER_VARIANTS  # exp_ray: the ray-map oracle (opt in)
    # One run per seed and variant (the same data; init, batch order and context draws
    # differ). Tables pool the seeds.
    seeds: tuple[int, ...] = (0,)
    # Seed of what every run shares: the encoder pretraining and the tiny Qwen. Its own
    # field (not the first of ``seeds``), so more seeds can be added to a folder later
    # (``--train.seeds 3 4``) and reuse the shared stages instead of redoing them all.
    shared_seed: int = 0
    # rgb: steps of encoder pretraining on the rendered keypoints before the three runs
    # (icwm.train.pretrain; the stand-in for a pretrained vision tower); 0: from scratch.
    encoder_pretrain_steps: int = 800
    # rgb icwm with a "camera" ray estimate: steps of TCP detector training
    # (icwm.train.tcp_detector) on the run's demo frames and its own probe clips, recorded
    # again with keypoints into tcp_probes/ (the same seeds: the same clips). Every icwm
    # run is then evaluated a second time as "icwm_geo", with ray_source="clips_geometry"
    # (its clips' TCP motion names the azimuth; icwm.models.clip_geometry). 0: none.
    tcp_detector_steps: int = 0
    # The detector's zoom augmentation (TcpDetectorConfig.zoom): training frames magnified
    # by up to this factor about the image centre, their TCP points with them. 1: none.
    tcp_detector_zoom: float = 1.0
    # torch threads while training; 0: torch's default. 1 is ~3x faster on a 2-core
    # machine shared with other jobs (measured), the default is faster alone. (not hashed)
    threads: int = 0
    # Side processes for the trainings and the TCP detector (icwm.pipeline.schedule): each
    # starts once what it reads is done, while the main process evaluates the models
    # trained so far; 0: every stage in the main process, in order. With threads 1, 2 keeps
    # both cores of a 2-core machine busy. The same results either way. (not hashed)
    jobs: int = 0
    # Write the tiny randomly initialised Qwen2.5-VL (icwm.models.qwen.tiny, no download)
    # under <out>/qwen-tiny and train model.backbone="qwen" on it (the qwen-tiny preset).
    qwen_tiny: bool = False

    steps = _from_run("steps")
    batch_size = _from_run("batch_size")
    lr = _from_run("lr")
    warmup_steps = _from_run("warmup_steps")
    mixed_precision = _from_run("mixed_precision")
    num_workers = _from_run("num_workers")
    ckpt_every = _from_run("ckpt_every")
    random_crop = _from_run("random_crop")
    context_pool_per_view = _from_run("context_pool_per_view")
    model = _from_run("model")

    @property
    def context_source(self) -> str:
        return self.run.data.context_source

    def replace(self, **changes: object) -> TrainStage:
        """``dataclasses.replace`` that also takes the names of ``_RUN_NAMES`` and
        ``context_source`` (they change ``run``)."""
        run = {k: changes.pop(k) for k in _RUN_NAMES if k in changes}
        if "context_source" in changes:
            source = changes.pop("context_source")
            run["data"] = dataclasses.replace(self.run.data, context_source=source)
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **run), **changes)


@dataclasses.dataclass(frozen=True)
class EvalStage:
    """Closed-loop evaluation of every model on seen + unseen azimuths, then the ICWM
    context ablations, then the configurations no training view had.

    ``harness`` is ``icwm eval``'s own config, its flags at this level (``--eval.episodes``,
    ``--eval.azimuths``, ...): episodes per task and viewpoint (fixed initial states
    0..episodes-1), the step limit (0: the task family's), the actions of each predicted
    chunk executed before replanning (2 of 5: a pretrained-encoder EXP scored 29/40 on
    seen views vs 25/40 with the whole chunk), probes per episode, seed, processes."""

    harness: Annotated[EvalConfig, tyro.conf.arg(name="")] = EvalConfig(
        checkpoint=PIPELINE, azimuths="all", episodes=10, execute_steps=2, n_probes=20, workers=2
    )
    ablations: tuple[ContextAblation, ...] = ABLATIONS
    ablation_azimuths: str = "heldout"  # "all" to run them on the seen views too
    # Configurations no training view had, at the training azimuths: each (axis, value)
    # moves one camera setting away from the nominal; ``shift_episodes`` per task x view.
    shifts: tuple[tuple[ShiftAxis, float], ...] = ()
    shift_azimuths: str = "train"
    shift_episodes: int = 5
    # icwm_geo (train.tcp_detector_steps): what its clips' geometry reads in place of the
    # estimate (azimuth; view: and elevation; camera: and distance) and from which clips
    # (the step's drawn N, or the episode's whole probe pool)
    icwm_geo_reads: GeometryReads = "azimuth"
    icwm_geo_clips: GeometryClips = "drawn"
    # and whether it reads them a second time without the clips whose motion misses the
    # first reading's by more than this many times the median clip's (0: one reading)
    icwm_geo_outliers: float = 0.0
    # With icwm_geo, which evaluations read icwm the plain way too (its learned camera
    # estimate): all (main, ablations, shifts), or the main one only, the ablations and
    # shifts then going to icwm_geo alone (which the report's targets then judge).
    icwm_plain_evals: Literal["all", "main"] = "all"
    # Scenes (initial states) per held-out azimuth, the unseen split: 0 keeps
    # harness.episodes; more adds the episodes after them there, in stages of their own
    # (more_<run>) pooled into the tables. Every seed and model meets the same scenes, so
    # they, not the episodes, set how well a difference is known: 10 per view give ICWM -
    # MV to about +-10 points, 50 to about +-5 (icwm.eval.stats.clustered_difference).
    heldout_episodes: int = 0

    def __post_init__(self) -> None:
        if self.heldout_episodes and self.heldout_episodes <= self.harness.episodes:
            raise ValueError(
                f"eval.heldout_episodes {self.heldout_episodes}: more than harness.episodes "
                f"({self.harness.episodes}) to add scenes at the held-out azimuths, or 0"
            )
        if any(axis == "camera_distance" for axis, _ in self.shifts):
            deprecated("eval.shifts axis camera_distance", "distance")
            shifts = tuple(("distance" if a == "camera_distance" else a, v) for a, v in self.shifts)
            object.__setattr__(self, "shifts", shifts)


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """The cross-view experiment end to end (``icwm quickstart``, ``icwm run --preset``)."""

    out: str = "runs/quickstart"  # dataset/, tokenizer/, checkpoints/, results/, report.md
    data: DataStage = DataStage()
    tokenizer: FitConfig = TOKENIZER
    train: TrainStage = TrainStage()
    eval: EvalStage = EvalStage()
    # the name shown in the report; the CLI's --preset NAME (names above) starts from that
    # preset and sets it
    preset: str = "cpu"
    force: bool = False  # rerun every stage even if it is marked done
    # Print every stage with its inputs, outputs and estimated cost (here and on one GPU),
    # then stop: nothing runs, nothing is written (icwm.pipeline.dryrun).
    dry_run: bool = False

    def __post_init__(self) -> None:
        from icwm.envs.tasks import resolve_tasks

        check_set_by_pipeline(self)
        d, e = self.data, self.eval
        if d.env == "tabletop":  # LIBERO tasks are checked by its own suites
            resolve_tasks(d.tasks)
        check_view_fields("eval.ablation", e.ablation_azimuths)
        for owner, name, value in (
            ("train", "steps", self.train.steps), ("train", "batch_size", self.train.batch_size),
        ):  # fmt: skip
            check_min(owner, name, value, 1)
        check_min("train", "jobs", self.train.jobs, 0)
        check_min("train", "threads", self.train.threads, 0)
        bad = [v for v in self.train.variants if v not in VARIANTS]
        if bad or not self.train.variants:
            raise ValueError(f"train.variants {self.train.variants}: choose from {VARIANTS}")
        bad = [a for a in self.eval.ablations if a not in ABLATIONS]
        if bad:
            raise ValueError(f"unknown ablations {bad}; valid: {', '.join(ABLATIONS)}")
        if self.eval.ablations and "icwm" not in self.train.variants:
            raise ValueError("the context ablations evaluate icwm: add it to train.variants")
        if self.train.encoder_pretrain_steps and self.train.model.obs_mode != "rgb":
            raise ValueError("train.encoder_pretrain_steps pretrains the RGB encoder: rgb only")
        if self.train.model.small.freeze_image_encoder and not self.train.encoder_pretrain_steps:
            raise ValueError(
                "train.model.small.freeze_image_encoder needs train.encoder_pretrain_steps > 0"
            )
        if self.train.tcp_detector_steps:
            m = self.train.model
            need = {
                "icwm in train.variants": "icwm" in self.train.variants,
                "train.model.obs_mode rgb": m.obs_mode == "rgb",
                "train.model.small.ray_estimate": m.small.ray_estimate,
                "train.model.small.ray_estimate_form camera": m.small.ray_estimate_form == "camera",
                "probe-pool context (train.context_source probes)": self.train.context_source
                == "probes",
            }
            missing = [k for k, ok in need.items() if not ok]
            if missing:
                raise UserError(
                    "train.tcp_detector_steps evaluates icwm with its clips' geometry; it "
                    f"needs {', '.join(need)} (missing: {', '.join(missing)})"
                )
        geometry = (self.eval.icwm_geo_reads, self.eval.icwm_geo_clips)
        read_twice = self.eval.icwm_geo_outliers != 0
        if (geometry != DEFAULT_GEOMETRY or read_twice) and not self.train.tcp_detector_steps:
            raise UserError(
                "eval.icwm_geo_reads / eval.icwm_geo_clips / eval.icwm_geo_outliers say how "
                "icwm_geo reads its clips; they need train.tcp_detector_steps > 0 (the preset "
                "science-geometry)"
            )
        if self.eval.icwm_geo_outliers < 0:
            raise UserError(
                f"eval.icwm_geo_outliers {self.eval.icwm_geo_outliers:g}: a factor >= 0 (0: "
                "read the clips once)"
            )
        if self.train.tcp_detector_zoom != 1.0 and not (
            self.train.tcp_detector_steps and self.train.tcp_detector_zoom > 1.0
        ):
            raise UserError(
                f"train.tcp_detector_zoom {self.train.tcp_detector_zoom:g}: the TCP detector's "
                "zoom augmentation is a factor > 1 (1: none) and needs "
                "train.tcp_detector_steps > 0"
            )
        if self.eval.icwm_plain_evals != "all" and not self.train.tcp_detector_steps:
            raise UserError(
                f"eval.icwm_plain_evals {self.eval.icwm_plain_evals!r} leaves icwm's ablations "
                "and shifts to icwm_geo: it needs train.tcp_detector_steps > 0 (the preset "
                "science-geometry); without icwm_geo keep 'all'"
            )
        if self.train.qwen_tiny and self.train.model.backbone != "qwen":
            raise ValueError("train.qwen_tiny writes a Qwen checkpoint: model.backbone='qwen'")
        if self.train.model.use_proprio:
            raise ValueError("no proprio: with it one image reveals the azimuth (MISSION.md)")
        if not self.train.seeds or len(set(self.train.seeds)) != len(self.train.seeds):
            raise ValueError(f"train.seeds {self.train.seeds}: give one or more distinct seeds")
        if d.camera_settings and self.nominal_camera not in d.camera_settings:
            raise ValueError(
                f"data.camera_settings {d.camera_settings} must include the nominal "
                f"setting {self.nominal_camera} (data.render.elevation_deg, "
                "data.render.distance, data.render.fovy_deg): the seen-view evaluation uses it"
            )
        self._check_azimuth_offsets()
        for axis, value in e.shifts:
            trained = {dict(zip(_AXES, c, strict=True))[axis] for c in self.camera_settings}
            lo, hi = min(trained), max(trained)
            if lo <= value <= hi:
                raise ValueError(
                    f"eval.shifts ({axis}, {value}) lies inside the trained range [{lo}, {hi}]: "
                    "a configuration no training view had must lie outside it"
                )

    def _check_azimuth_offsets(self) -> None:
        offsets, n = self.data.azimuth_offsets, len(self.camera_settings)
        if not offsets:
            return
        if len(offsets) != n:
            raise UserError(
                f"data.azimuth_offsets {offsets} has {len(offsets)} values; give one per "
                f"camera setting ({n}: {self.camera_settings})"
            )
        if offsets[self.camera_settings.index(self.nominal_camera)] != 0:
            raise UserError(
                f"data.azimuth_offsets: the nominal setting {self.nominal_camera}'s must be 0 "
                "(the seen-view evaluation is at the exact training azimuths)"
            )
        for k in range(n):
            for az in self.setting_azimuths(k):
                gap = min(_angle_gap(az, h) for h in HELDOUT_AZIMUTHS)
                if gap < MIN_HELDOUT_GAP_DEG:
                    raise UserError(
                        f"data.azimuth_offsets[{k}] = {offsets[k]:g} puts a training camera at "
                        f"{az:g} deg, {gap:g} deg from a held-out azimuth {HELDOUT_AZIMUTHS}; "
                        f"keep every turned camera >= {MIN_HELDOUT_GAP_DEG:g} deg away"
                    )

    def setting_azimuths(self, k: int) -> tuple[float, ...]:
        """The azimuths camera setting ``k`` is rendered and probed at: the training
        azimuths turned by its ``data.azimuth_offsets`` value (degrees in [0, 360))."""
        offsets = self.data.azimuth_offsets
        off = offsets[k] if offsets else 0.0
        return tuple((a + off) % 360.0 for a in resolve_azimuths(self.data.render.azimuths))

    def setting_azimuth_spec(self, k: int) -> str:
        """``setting_azimuths(k)`` as a render / probe ``azimuths`` value (the render's own
        spec, e.g. ``"train"``, when the setting is not turned, so its hash is unchanged)."""
        offsets = self.data.azimuth_offsets
        if not offsets or offsets[k] == 0:
            return self.data.render.azimuths
        return ",".join(f"{a:g}" for a in self.setting_azimuths(k))

    @property
    def trained_azimuths(self) -> tuple[float, ...]:
        """Every training camera's azimuth (degrees, sorted), over all camera settings."""
        n = len(self.camera_settings)
        return tuple(sorted({a for k in range(n) for a in self.setting_azimuths(k)}))

    @property
    def trained_views(self) -> str:
        """Every training camera's azimuth as a ``DatasetConfig.views`` spec (the render's
        own spec when no setting is turned)."""
        if not any(self.data.azimuth_offsets):
            return self.data.render.azimuths
        return ",".join(f"{a:g}" for a in self.trained_azimuths)

    @property
    def nominal_camera(self) -> CameraSetting:
        r = self.data.render
        return (r.elevation_deg, r.distance, r.fovy_deg)

    @property
    def camera_settings(self) -> tuple[CameraSetting, ...]:
        """Every training camera setting (the nominal alone unless data.camera_settings)."""
        return self.data.camera_settings or (self.nominal_camera,)

    def model_for(self, variant: str) -> ModelConfig:
        """The shared backbone as ``variant``, at the rendered image size."""
        return dataclasses.replace(
            self.train.model, variant=variant, image_size=self.data.render.image_size
        )


_AXES = ("elevation_deg", "distance", "fovy_deg")  # the order of a CameraSetting


def _angle_gap(a: float, b: float) -> float:
    """Degrees between two azimuths along the shorter arc."""
    return abs((a - b + 180.0) % 360.0 - 180.0)
