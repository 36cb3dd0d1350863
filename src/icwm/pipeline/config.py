"""The quickstart pipeline's config: one frozen value per stage group, and the presets.

``PipelineConfig()`` *is* the ``cpu`` preset (what ``icwm quickstart`` runs with no flags);
``PRESETS`` adds ``tiny`` (CI), ``cpu-large`` (an hour or two), ``gpu`` (the paper's
scale of data; a correct config, not runnable on this machine) and ``keypoints`` (perfect
keypoints instead of images: the fast, decisive check that the context is used). Every
field that changes a result is part of its stage's hash (see ``icwm.pipeline.stages``);
fields that only change how fast it runs (workers, out) are not.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from icwm.envs.psi import CameraConfig
from icwm.models.config import ModelConfig
from icwm.models.qwen.config import QwenConfig

VARIANTS = ("mv", "exp", "icwm")
ABLATIONS = ("no_actions", "no_images", "no_context", "false_context")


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
    layout: Literal["box", "disc"] = "box"  # object placement (demos and evaluation)
    # The third-person camera's orbit radius and field of view (training and evaluation).
    camera_distance: float = CameraConfig.distance
    fovy_deg: float = CameraConfig.fovy_deg
    train_probes: int = 2000  # probe clips per training view (train.context_source=probes)
    train_probes_per_scene: int = 5  # clips per scene (reset) of those pools
    workers: int = 0  # render / probe processes; 0: one per core (not hashed)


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
    variants: tuple[str, ...] = VARIANTS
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
    seed: int = 0
    # rgb: steps of encoder pretraining on the rendered keypoints before the three runs
    # (icwm.models.pretrain; the stand-in for a pretrained vision tower); 0: from scratch.
    encoder_pretrain_steps: int = 800
    mixed_precision: Literal["no", "bf16", "fp16"] = "no"
    num_workers: int = 0  # DataLoader processes (not hashed)
    # torch threads while training; 0: torch's default. 1 is ~3x faster on a 2-core
    # machine shared with other jobs (measured), the default is faster alone. (not hashed)
    threads: int = 0
    ckpt_every: int = 200  # (not hashed) a killed run resumes from the last one
    # Write the tiny randomly initialised Qwen2.5-VL (icwm.models.qwen.tiny, no download)
    # under <out>/qwen-tiny and train model.backbone="qwen" on it (the qwen-tiny preset).
    qwen_tiny: bool = False


@dataclasses.dataclass(frozen=True)
class EvalStage:
    """Closed-loop evaluation of every model on seen + unseen azimuths, then the ICWM
    context ablations."""

    azimuths: str = "all"  # the 8 seen + 6 unseen
    episodes: int = 10  # per task and viewpoint (fixed initial states 0..episodes-1)
    ablations: tuple[str, ...] = ABLATIONS
    ablation_azimuths: str = "heldout"  # "all" to run them on the seen views too
    n_probes: int = 20
    max_steps: int = 0  # 0: the task family's limit
    # Actions of each predicted chunk executed before replanning (0: all). 2 of 5: a
    # pretrained-encoder EXP scored 29/40 on seen views vs 25/40 with the whole chunk.
    execute_steps: int = 2
    seed: int = 7
    workers: int = 2  # processes (not hashed)
    gif_episodes: int = 0  # GIFs per task x viewpoint (not hashed)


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

    def __post_init__(self) -> None:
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

    def model_for(self, variant: str) -> ModelConfig:
        """The shared backbone as ``variant``, at the rendered image size."""
        return dataclasses.replace(
            self.train.model, variant=variant, image_size=self.data.image_size
        )


_TINY_MODEL = ModelConfig(
    obs_mode="rgb",
    clip_layout="fused",
    d_model=32,
    n_layer=1,
    n_head=2,
    conv_channels=(8, 8),
    spatial_keypoints=4,
    n_context=2,
    freeze_image_encoder=True,
    clip_bilinear=True,
)

PRESETS: dict[str, PipelineConfig] = {
    # The paper's backbone end to end on a CPU: the tiny random Qwen2.5-VL (2 layers, 64
    # wide), 64 px renders resized to 56 px (4 tokens per image), N=5, a few steps per
    # variant, probing on two seen and two unseen views. Checks the path, not success.
    "qwen-tiny": PipelineConfig(
        out="runs/qwen-tiny",
        data=DataStage(episodes=8, train_probes=10, train_probes_per_scene=5, workers=1),
        train=TrainStage(
            model=ModelConfig(
                backbone="qwen",
                obs_mode="rgb",
                n_context=5,
                max_action_tokens=12,
                qwen=QwenConfig(dtype="float32", image_size=56),
            ),
            steps=4,
            batch_size=4,
            lr=1e-3,
            warmup_steps=1,
            ckpt_every=4,
            encoder_pretrain_steps=0,
            threads=1,
            qwen_tiny=True,
        ),
        eval=EvalStage(
            azimuths="30,60,45,135",
            episodes=1,
            max_steps=10,
            n_probes=20,
            ablations=("no_images",),
            ablation_azimuths="45",
            workers=1,
        ),
        preset="qwen-tiny",
    ),  # fmt: skip
    # CI: every stage on a handful of episodes; asserts structure, not success.
    "tiny": PipelineConfig(
        out="runs/quickstart-tiny",
        data=DataStage(
            tasks="reach_red_block",
            episodes=8,
            train_probes=6,
            train_probes_per_scene=3,
            workers=1,
        ),  # fmt: skip
        train=TrainStage(
            model=_TINY_MODEL,
            steps=6,
            batch_size=8,
            warmup_steps=2,
            ckpt_every=3,
            encoder_pretrain_steps=5,
        ),  # fmt: skip
        eval=EvalStage(episodes=1, max_steps=10, n_probes=3, workers=1),
        preset="tiny",
    ),
    # icwm quickstart: the defaults above (reach_red_block, 1000 spread demos, 64 px, an
    # encoder pretrained on the rendered keypoints, 2-layer fused model).
    "cpu": PipelineConfig(),
    # An hour or two: more demos, longer training, 20 episodes per task x viewpoint, and
    # the ablations on the seen views too.
    "cpu-large": PipelineConfig(
        out="runs/quickstart-large",
        data=DataStage(tasks="reach", episodes=1000),
        train=TrainStage(
            model=dataclasses.replace(PipelineConfig().train.model, n_layer=4),
            steps=4000,
            batch_size=64,
        ),
        eval=EvalStage(episodes=20, ablation_azimuths="all"),
        preset="cpu-large",
    ),
    # The paper's scale of data: all 11 tasks, 200 demos each, 96 px, 50 episodes per task
    # x viewpoint (550 per viewpoint), a 6-layer small backbone; a GPU job.
    "gpu": PipelineConfig(
        out="runs/quickstart-gpu",
        data=DataStage(tasks="all", episodes=200, image_size=96),
        # all tasks move the gripper and rotate: FAST's own scale, a larger vocabulary
        tokenizer=TokenizerStage(vocab_size=1024, scale=10.0),
        train=TrainStage(
            model=ModelConfig(
                obs_mode="rgb",
                clip_layout="fused",
                d_model=256,
                n_layer=6,
                n_head=8,
                conv_channels=(32, 64, 64),
                spatial_keypoints=32,
            ),
            steps=30_000,
            batch_size=256,
            lr=5e-4,
            warmup_steps=1000,
            mixed_precision="bf16",
            context_source="segments",  # the paper's; these tasks' demos are long enough
            num_workers=8,
            ckpt_every=2000,
        ),
        eval=EvalStage(episodes=50, ablation_azimuths="all", workers=16),
        preset="gpu",
    ),
    # Perfect keypoints (the TCP and the 8 objects projected into the camera; no robot-base
    # point, no proprio), so one observation does not reveal the azimuth: MV must fail, EXP
    # must succeed and ICWM must read the azimuth from its clips. One token per keypoint with
    # Fourier features, the setting that left the no-information plateau quickest in the
    # synthetic trials (icwm.models.synthetic); the slow test tests/pipeline/
    # test_keypoints_learning.py runs this preset.
    "keypoints": PipelineConfig(
        out="runs/keypoints",
        # disc: on the default box layout one frame's keypoints reveal the azimuth
        # (benchmarks/azimuth_from_one_frame.py), so MV would not be context-free.
        # One task: with the 4 reach tasks even the oracle did not learn to pick the named
        # object in 700 steps (held-out action cosine 0.31), with one it did (0.88).
        data=DataStage(tasks="reach_red_block", episodes=1000, start_spread_m=0.08, layout="disc"),
        train=TrainStage(
            model=ModelConfig(
                obs_mode="keypoints",
                clip_layout="fused",
                d_model=64,
                n_layer=2,
                n_head=4,
                keypoint_hidden=64,
                keypoint_tokens=True,
                keypoint_frequencies=4,
                # without the products icwm's loss tracked mv's for all 700 steps (1.25 vs
                # 1.24 at step 570, probe context); with them it fell below exp's (0.88 vs
                # 0.94): offline runs of this preset's data, 2026-12-13.
                clip_bilinear=True,
            ),
            steps=700,
            batch_size=256,
            lr=2e-3,
            encoder_pretrain_steps=0,  # no images
            threads=1,
        ),
        eval=EvalStage(episodes=20, ablations=("no_context", "false_context")),
        preset="keypoints",
    ),
}
