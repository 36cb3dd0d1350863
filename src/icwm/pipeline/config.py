"""The quickstart pipeline's config: one frozen value per stage group.

``PipelineConfig()`` *is* the ``cpu`` preset (what ``icwm quickstart`` runs with no flags);
the named presets are in ``icwm.pipeline.presets``. Every
field that changes a result is part of its stage's hash (see ``icwm.pipeline.stages``);
fields that only change how fast it runs (workers, out) are not.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from icwm.envs.psi import CameraConfig, check_view_fields
from icwm.envs.tasks import LayoutName
from icwm.errors import check_min
from icwm.models.config import VARIANTS, ModelConfig, Variant
from icwm.types import CONTEXT_ABLATIONS as ABLATIONS
from icwm.types import ContextAblation

# Selectable variants; a preset's train.variants picks which run (default: the paper's three).
PAPER_VARIANTS: tuple[Variant, ...] = ("mv", "exp", "icwm")  # (VARIANTS: icwm.models.config)
# A camera setting of the training rig: (elevation_deg, distance, fovy_deg).
CameraSetting = tuple[float, float, float]
# Camera axes a "configuration no training view had" moves (EvalConfig's field names).
ShiftAxis = Literal["elevation_deg", "camera_distance", "fovy_deg"]


@dataclasses.dataclass(frozen=True)
class DataStage:
    """Expert demos (``data collect``), their multi-view replay (``data render``) and,
    when training reads probe clips, the per-view probe pools (``data probe``).

    Probe pools need many scenes: 400 clips per view from 20 scenes were memorised
    (keypoints, 2026-12-13: NLL 0.83 with those clips as context, 1.40 with fresh probes,
    above MV's 1.20); 2000 from 400 scenes were not (1.01 vs 1.02; false context 2.11;
    ``benchmarks/context_generalisation.py``).
    """

    # One task: reaching the red block from 8 views is what the oracle EXP learns within
    # a CPU budget (docs/quickstart.md); "reach" (4 tasks) needs the instruction too.
    tasks: str = "reach_red_block"  # suite, task or comma list (icwm.envs.tasks)
    episodes: int = 1000  # expert demos per task (seeds 0..episodes-1)
    azimuths: str = "train"  # views rendered for training (the paper's 8)
    image_size: int = 64  # RGB side; the model and the evaluation use the same
    # Demos start the TCP up to this far from home (collect): 150 demos from home were
    # memorised (train loss down, held-out NLL up); 1000 spread ones were not.
    start_spread_m: float = 0.08
    layout: LayoutName = "box"  # object placement (demos and evaluation)
    # The third-person camera's orbit radius and field of view (training and evaluation).
    camera_distance: float = CameraConfig.distance
    fovy_deg: float = CameraConfig.fovy_deg
    # Training cameras beyond one fixed setting: each (elevation_deg, distance, fovy_deg)
    # is rendered at every training azimuth, episode i at setting i % len (so the demos are
    # split between them, not replayed once per setting), each with its own probe pools.
    # Empty: only (CameraConfig.elevation_deg, camera_distance, fovy_deg). When given, that
    # nominal setting must be one of them (the seen-view evaluation uses it).
    camera_settings: tuple[CameraSetting, ...] = ()
    train_probes: int = 2000  # probe clips per training view (train.context_source=probes)
    train_probes_per_scene: int = 5  # clips per scene (reset) of those pools
    workers: int = 0  # render / probe processes; 0: one per core (not hashed)
    # "libero": tasks are LIBERO's ("libero_object:0", "libero_spatial", ...); demos from
    # the scripted experts or libero_hdf5, evaluation by LiberoBackend (pipeline/libero.py).
    env: Literal["tabletop", "libero"] = "tabletop"
    libero_hdf5: str = ""  # glob of official LIBERO demo files; "": scripted experts


@dataclasses.dataclass(frozen=True)
class TokenizerStage:
    """FAST on the demos' action chunks (``tokenizer fit``).

    unit, not FAST's quantile normalisation: the reach demos' rotation dims are +-0.002
    noise that quantiles stretch to [-1, 1], so every chunk carried ~7 mostly-noise tokens
    (vocab 512: 7.3 per chunk; unit: the noise rounds to 0). Scale 3 and a 64-id BPE give
    about one token per chunk (max abs reconstruction error 0.09 of the [-1, 1] range, which
    closed-loop replanning absorbs); measured on the cpu preset's demos, 2026-12-13:
    held-out token NLL 1.66 vs 3.75 (quantile, 512) and 1.85 (unit, 64, scale 10).
    """

    kind: Literal["fast", "binning"] = "fast"
    vocab_size: int = 64
    scale: float = 3.0
    normalize: Literal["quantile", "unit"] = "unit"


@dataclasses.dataclass(frozen=True)
class TrainStage:
    """mv, exp and icwm: the same backbone, data, steps and batch (only the variant and so
    the context differ)."""

    # variant and image_size are set per run by the pipeline (from the run and DataStage).
    # The encoder is pretrained (encoder_pretrain_steps) and then frozen, so every frame's
    # features are computed once and a step costs the transformer only: RGB exp at d_model
    # 64, batch 128, 1500 steps reached 74/80 on the seen views (26% with the encoder
    # trained along at d_model 128, batch 64, 800 steps). clip_bilinear: see ModelConfig.
    model: ModelConfig = ModelConfig(
        obs_mode="rgb", clip_layout="fused", d_model=64, n_layer=2, n_head=4,
        freeze_image_encoder=True, clip_bilinear=True,
    )  # fmt: skip
    variants: tuple[Variant, ...] = PAPER_VARIANTS  # exp_ray: the ray-map oracle (opt in)
    # probes: the paper trains on demo segments, but the reach demos are short (median
    # 3 steps; 5% longer than a 5-step clip) and move unlike the random probes read at
    # evaluation, so icwm trains on probe pools recorded like the evaluation's.
    context_source: Literal["segments", "probes"] = "probes"
    # icwm: a batch's rows of one view share this many clips, each encoded once (0: every
    # row its own N, as the paper). Measured at batch 64, N=5, 64 px on this CPU with the
    # encoder training: an icwm step cost 6.5x an exp step with 0; see
    # icwm.train.batches.SharedContextPool. A frozen encoder's features are precomputed.
    context_pool_per_view: int = 0

    steps: int = 1000  # optimizer steps per variant
    batch_size: int = 128  # samples per step
    lr: float = 2e-3  # peak learning rate (warmup, then cosine decay)
    warmup_steps: int = 100
    # One run per seed and variant (the same data; init, batch order and context draws
    # differ); the encoder is pretrained once, with the first seed. Tables pool the seeds.
    seeds: tuple[int, ...] = (0,)
    # rgb: steps of encoder pretraining on the rendered keypoints before the three runs
    # (icwm.models.pretrain; the stand-in for a pretrained vision tower); 0: from scratch.
    encoder_pretrain_steps: int = 800
    mixed_precision: Literal["no", "bf16", "fp16"] = "no"
    num_workers: int = 0  # DataLoader processes (not hashed)
    # torch threads while training; 0: torch's default. 1 is ~3x faster on a 2-core
    # machine shared with other jobs (measured), the default is faster alone. (not hashed)
    threads: int = 0
    ckpt_every: int = 200  # (not hashed) a killed run resumes from the last one
    # Pad + random crop of every training image by up to this many pixels (0: off); with
    # the frozen encoder the frames are then encoded every step (TrainConfig.random_crop).
    random_crop: int = 0
    # Write the tiny randomly initialised Qwen2.5-VL (icwm.models.qwen.tiny, no download)
    # under <out>/qwen-tiny and train model.backbone="qwen" on it (the qwen-tiny preset).
    qwen_tiny: bool = False


@dataclasses.dataclass(frozen=True)
class EvalStage:
    """Closed-loop evaluation of every model on seen + unseen azimuths, then the ICWM
    context ablations."""

    azimuths: str = "all"  # the 8 seen + 6 unseen
    episodes: int = 10  # per task and viewpoint (fixed initial states 0..episodes-1)
    ablations: tuple[ContextAblation, ...] = ABLATIONS
    ablation_azimuths: str = "heldout"  # "all" to run them on the seen views too
    n_probes: int = 20
    max_steps: int = 0  # 0: the task family's limit
    # Actions of each predicted chunk executed before replanning (0: all). 2 of 5: a
    # pretrained-encoder EXP scored 29/40 on seen views vs 25/40 with the whole chunk.
    execute_steps: int = 2
    seed: int = 7
    workers: int = 2  # processes (not hashed)
    gif_episodes: int = 0  # GIFs per task x viewpoint (not hashed)
    # Configurations no training view had, at the training azimuths: each (axis, value)
    # moves one camera setting away from the nominal; ``shift_episodes`` per task x view.
    shifts: tuple[tuple[ShiftAxis, float], ...] = ()
    shift_azimuths: str = "train"
    shift_episodes: int = 5


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """The cross-view experiment end to end (``icwm quickstart``, ``icwm run --preset``)."""

    out: str = "runs/quickstart"  # dataset/, tokenizer/, checkpoints/, results/, report.md
    data: DataStage = DataStage()
    tokenizer: TokenizerStage = TokenizerStage()
    train: TrainStage = TrainStage()
    eval: EvalStage = EvalStage()
    preset: str = "cpu"  # the name shown in the report
    force: bool = False  # rerun every stage even if it is marked done
    # Print every stage with its inputs, outputs and estimated cost (here and on one GPU),
    # then stop: nothing runs, nothing is written (icwm.pipeline.dryrun).
    dry_run: bool = False

    def __post_init__(self) -> None:
        from icwm.envs.tasks import resolve_tasks

        d, e = self.data, self.eval
        if d.env == "tabletop":  # LIBERO tasks are checked by its own suites
            resolve_tasks(d.tasks)
        check_view_fields("data", d.azimuths, None, d.camera_distance, d.fovy_deg, d.image_size)
        check_view_fields("eval", e.azimuths)
        check_view_fields("eval.ablation", e.ablation_azimuths)
        for owner, name, value in (
            ("data", "episodes", d.episodes), ("data", "train_probes", d.train_probes),
            ("data", "train_probes_per_scene", d.train_probes_per_scene),
            ("train", "steps", self.train.steps), ("train", "batch_size", self.train.batch_size),
            ("eval", "episodes", e.episodes), ("eval", "n_probes", e.n_probes),
        ):  # fmt: skip
            check_min(owner, name, value, 1)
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
        if self.train.model.freeze_image_encoder and not self.train.encoder_pretrain_steps:
            raise ValueError(
                "train.model.freeze_image_encoder needs train.encoder_pretrain_steps > 0"
            )
        if self.train.qwen_tiny and self.train.model.backbone != "qwen":
            raise ValueError("train.qwen_tiny writes a Qwen checkpoint: model.backbone='qwen'")
        if self.train.model.use_proprio:
            raise ValueError("no proprio: with it one image reveals the azimuth (MISSION.md)")
        if not self.train.seeds or len(set(self.train.seeds)) != len(self.train.seeds):
            raise ValueError(f"train.seeds {self.train.seeds}: give one or more distinct seeds")
        if self.data.camera_settings and self.nominal_camera not in self.data.camera_settings:
            raise ValueError(
                f"data.camera_settings {self.data.camera_settings} must include the nominal "
                f"setting {self.nominal_camera} (elevation, data.camera_distance, "
                "data.fovy_deg): the seen-view evaluation uses it"
            )
        for axis, value in self.eval.shifts:
            trained = {dict(zip(_AXES, c, strict=True))[axis] for c in self.camera_settings}
            lo, hi = min(trained), max(trained)
            if lo <= value <= hi:
                raise ValueError(
                    f"eval.shifts ({axis}, {value}) lies inside the trained range [{lo}, {hi}]: "
                    "a configuration no training view had must lie outside it"
                )

    @property
    def nominal_camera(self) -> CameraSetting:
        return (CameraConfig.elevation_deg, self.data.camera_distance, self.data.fovy_deg)

    @property
    def camera_settings(self) -> tuple[CameraSetting, ...]:
        """Every training camera setting (the nominal alone unless data.camera_settings)."""
        return self.data.camera_settings or (self.nominal_camera,)

    def model_for(self, variant: str) -> ModelConfig:
        """The shared backbone as ``variant``, at the rendered image size."""
        return dataclasses.replace(
            self.train.model, variant=variant, image_size=self.data.image_size
        )


_AXES = ("elevation_deg", "camera_distance", "fovy_deg")  # the order of a CameraSetting
