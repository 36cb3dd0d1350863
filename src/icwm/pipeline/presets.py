"""The named presets of ``icwm run --preset NAME`` (``icwm quickstart`` runs ``cpu``).

One registry, each name once: ``tiny`` (CI), ``cpu`` (the quickstart), ``cpu-large``,
``gpu`` (the paper's scale of data; not runnable here), ``science`` (several seeds and
camera settings: the benchmark of docs/science.md), ``science-camera`` (the same with
the camera-estimate recipe), ``science-geometry`` (that, with icwm also read through its
clips' geometry), ``keypoints`` (perfect keypoints),
and the LIBERO and Qwen presets.
"""

from __future__ import annotations

import dataclasses

from icwm.models.config import ModelConfig, SmallBackboneConfig
from icwm.models.qwen.config import QwenConfig
from icwm.pipeline.config import (
    PAPER_VARIANTS,
    TOKENIZER,
    TRAIN,
    DataStage,
    EvalStage,
    PipelineConfig,
    TrainStage,
)
from icwm.registry import register

# The stages' own defaults, which the presets change a few fields of.
_rep = dataclasses.replace
_COLLECT, _RENDER, _PROBE = DataStage().collect, DataStage().render, DataStage().probe
_HARNESS = EvalStage().harness
# The paper's three models and the stronger oracle exp_ray (camera as per-pixel ray maps).
WITH_RAY_ORACLE = ("mv", "exp", "exp_ray", "icwm")

_TINY_MODEL = ModelConfig(
    obs_mode="rgb",
    n_context=2,
    small=SmallBackboneConfig(
        clip_layout="fused",
        d_model=32,
        n_layer=1,
        n_head=2,
        conv_channels=(8, 8),
        spatial_keypoints=4,
        freeze_image_encoder=True,
        clip_bilinear=True,
    ),
)

# LIBERO (DataStage.env="libero"): libero_object's instructions are "pick up the <item>
# and place it in the basket"; the small backbone's word vocabulary needs those words.
_LIBERO_WORDS = (
    "pick", "up", "the", "and", "place", "it", "in", "basket", "alphabet", "soup", "cream",
    "cheese", "salad", "dressing", "bbq", "sauce", "ketchup", "tomato", "butter", "milk",
    "chocolate", "pudding", "orange", "juice",
)  # fmt: skip
_LIBERO_SMALL = PipelineConfig().train.model.with_small(
    instruction_vocab=SmallBackboneConfig().instruction_vocab + _LIBERO_WORDS
)
_LIBERO_TINY_MODEL = _TINY_MODEL.with_small(instruction_vocab=_LIBERO_SMALL.small.instruction_vocab)

PRESETS: dict[str, PipelineConfig] = {
    # The paper's backbone end to end on a CPU: the tiny random Qwen2.5-VL (2 layers, 64
    # wide), 64 px renders resized to 56 px (4 tokens per image), N=5, a few steps per
    # variant, probing on two seen and two unseen views. Checks the path, not success.
    "qwen-tiny": PipelineConfig(
        out="runs/qwen-tiny",
        data=DataStage(
            collect=_rep(_COLLECT, episodes=8),
            render=_rep(_RENDER, workers=1),
            probe=_rep(_PROBE, n_probes=10, probes_per_scene=5),
        ),
        train=TrainStage(
            run=_rep(
                TRAIN,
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
            ),
            encoder_pretrain_steps=0,
            threads=1,
            qwen_tiny=True,
        ),
        eval=EvalStage(
            harness=_rep(
                _HARNESS,
                azimuths="30,60,45,135",
                episodes=1,
                max_steps=10,
                n_probes=20,
                workers=1,
            ),
            ablations=("no_images",),
            ablation_azimuths="45",
        ),
        preset="qwen-tiny",
    ),  # fmt: skip
    # CI: every stage on a handful of episodes; asserts structure, not success.
    "tiny": PipelineConfig(
        out="runs/quickstart-tiny",
        data=DataStage(
            tasks="reach_red_block",
            collect=_rep(_COLLECT, episodes=8),
            render=_rep(_RENDER, workers=1),
            probe=_rep(_PROBE, n_probes=6, probes_per_scene=3),
        ),  # fmt: skip
        train=TrainStage(
            run=_rep(TRAIN, model=_TINY_MODEL, steps=6, batch_size=8, warmup_steps=2, ckpt_every=3),
            encoder_pretrain_steps=5,
            variants=("mv", "exp", "exp_ray", "icwm"),
        ),  # fmt: skip
        eval=EvalStage(harness=_rep(_HARNESS, episodes=1, max_steps=10, n_probes=3, workers=1)),
        preset="tiny",
    ),
    # icwm quickstart: the defaults above (reach_red_block, 1000 spread demos, 64 px, an
    # encoder pretrained on the rendered keypoints, 2-layer fused model), and beside the
    # paper's three models the ray-map oracle exp_ray (docs/exp_ray.md).
    "cpu": PipelineConfig(train=TrainStage(variants=WITH_RAY_ORACLE)),
    # An hour or two: more demos, longer training, 20 episodes per task x viewpoint, and
    # the ablations on the seen views too.
    "cpu-large": PipelineConfig(
        out="runs/quickstart-large",
        data=DataStage(tasks="reach", collect=_rep(_COLLECT, episodes=1000)),
        train=TrainStage(
            run=_rep(
                TRAIN,
                model=PipelineConfig().train.model.with_small(n_layer=4),
                steps=4000,
                batch_size=64,
            )
        ),
        eval=EvalStage(harness=_rep(_HARNESS, episodes=20), ablation_azimuths="all"),
        preset="cpu-large",
    ),
    # The paper's scale of data: all 11 tasks, 200 demos each, 96 px, 50 episodes per task
    # x viewpoint (550 per viewpoint), a 6-layer small backbone; a GPU job.
    "gpu": PipelineConfig(
        out="runs/quickstart-gpu",
        data=DataStage(
            tasks="all",
            collect=_rep(_COLLECT, episodes=200),
            render=_rep(_RENDER, image_size=96),
        ),
        # all tasks move the gripper and rotate: FAST's own scale, a larger vocabulary
        tokenizer=_rep(TOKENIZER, vocab_size=1024, scale=10.0),
        train=TrainStage(
            run=_rep(
                TRAIN,
                model=ModelConfig(
                    obs_mode="rgb",
                    small=SmallBackboneConfig(
                        clip_layout="fused",
                        d_model=256,
                        n_layer=6,
                        n_head=8,
                        conv_channels=(32, 64, 64),
                        spatial_keypoints=32,
                    ),
                ),
                steps=30_000,
                batch_size=256,
                lr=5e-4,
                warmup_steps=1000,
                mixed_precision="bf16",
                data=_rep(
                    TRAIN.data, context_source="segments"
                ),  # the paper's; these tasks' demos are long enough
                num_workers=8,
                ckpt_every=2000,
            )
        ),
        eval=EvalStage(harness=_rep(_HARNESS, episodes=50, workers=16), ablation_azimuths="all"),
        preset="gpu",
    ),
    # The science benchmark (issue 17): the quickstart's recipe on RGB from the third-person
    # camera, no proprio, the box layout, but trained over a spread of camera settings
    # (elevation 28-42 deg, distance 1.18-1.42 m, fov 41-49 deg around the nominal 35 deg /
    # 1.3 m / 45 deg; the azimuths stay the protocol's 8), 3 training seeds per model, and
    # evaluated also at camera settings outside every trained range (elevation 20 / 50,
    # distance 1.0 / 1.6) on the training azimuths. The demos are split between the
    # settings, so rendering costs what the quickstart's does.
    "science": PipelineConfig(
        out="runs/science",
        data=DataStage(
            camera_settings=(
                (35.0, 1.30, 45.0),
                (28.0, 1.18, 41.0),
                (42.0, 1.42, 49.0),
                (28.0, 1.42, 45.0),
                (42.0, 1.18, 45.0),
            ),
            probe=_rep(_PROBE, n_probes=1000),
        ),  # fmt: skip
        train=TrainStage(seeds=(0, 1, 2), variants=WITH_RAY_ORACLE),
        eval=EvalStage(
            ablations=("no_context", "false_context"),
            shifts=(
                ("elevation_deg", 20.0),
                ("elevation_deg", 50.0),
                ("distance", 1.0),
                ("distance", 1.6),
            ),
            shift_episodes=5,
        ),  # fmt: skip
        preset="science",
    ),
    # Perfect keypoints (the TCP and the 8 objects projected into the camera; no robot-base
    # point, no proprio), so one observation does not reveal the azimuth: MV must fail, EXP
    # must succeed and ICWM must read the azimuth from its clips. One token per keypoint with
    # Fourier features, the setting that left the no-information plateau quickest in the
    # synthetic trials (icwm.train.synthetic); the slow test tests/pipeline/
    # test_keypoints_learning.py runs this preset.
    "keypoints": PipelineConfig(
        out="runs/keypoints",
        # disc: on the default box layout one frame's keypoints reveal the azimuth
        # (benchmarks/azimuth_from_one_frame.py), so MV would not be context-free.
        # One task: with the 4 reach tasks even the oracle did not learn to pick the named
        # object in 700 steps (held-out action cosine 0.31), with one it did (0.88).
        data=DataStage(
            tasks="reach_red_block",
            collect=_rep(_COLLECT, episodes=1000, start_spread_m=0.08, layout="disc"),
        ),
        train=TrainStage(
            run=_rep(
                TRAIN,
                model=ModelConfig(
                    obs_mode="keypoints",
                    small=SmallBackboneConfig(
                        clip_layout="fused",
                        d_model=64,
                        n_layer=2,
                        n_head=4,
                        keypoint_hidden=64,
                        keypoint_tokens=True,
                        keypoint_frequencies=4,
                        # without the products icwm's loss tracked mv's for all 700 steps (1.25
                        # vs 1.24 at step 570, probe context); with them it fell below exp's
                        # (0.88 vs 0.94): offline runs of this preset's data, 2026-12-13.
                        clip_bilinear=True,
                    ),
                ),
                steps=700,
                batch_size=256,
                lr=2e-3,
            ),
            encoder_pretrain_steps=0,  # no images
            threads=1,
        ),
        eval=EvalStage(
            harness=_rep(_HARNESS, episodes=20), ablations=("no_context", "false_context")
        ),
        preset="keypoints",
    ),
    # LIBERO end to end, CI-sized (<= 10 min on 2 idle cores; tests/pipeline/
    # test_libero_tiny.py, slow): 1 scripted-expert demo of libero_object:0 replayed and
    # rendered from the 8 training azimuths, probe pools per view, the three tiny models,
    # closed-loop evaluation with probing at one seen (30) and one unseen (45) azimuth.
    # Asserts that every stage runs, not success.
    "libero-tiny": PipelineConfig(
        out="runs/libero-tiny",
        data=DataStage(
            env="libero",
            tasks="libero_object:0",
            collect=_rep(_COLLECT, episodes=1),
            render=_rep(_RENDER, workers=1),
            probe=_rep(_PROBE, n_probes=6, probes_per_scene=3),
        ),
        train=TrainStage(
            run=_rep(
                TRAIN, model=_LIBERO_TINY_MODEL, steps=6, batch_size=8, warmup_steps=2, ckpt_every=3
            ),
            encoder_pretrain_steps=5,
            threads=1,
        ),  # fmt: skip
        eval=EvalStage(
            harness=_rep(
                _HARNESS, azimuths="30,45", episodes=1, max_steps=10, n_probes=3, workers=1
            ),
            ablation_azimuths="45",
            ablations=("no_context", "false_context"),
        ),  # fmt: skip
        preset="libero-tiny",
    ),
    # LIBERO on this CPU in <= 90 min (estimate: icwm run --preset libero-cpu --dry-run):
    # 20 expert demos of libero_object:0 from the 8 training azimuths at 64 px, 400 probe
    # clips per view from 80 scenes, the quickstart's small model, 3 episodes (fixed init
    # states 0-2) per viewpoint on all 14 azimuths, ablations on the 6 unseen ones.
    "libero-cpu": PipelineConfig(
        out="runs/libero-cpu",
        data=DataStage(
            env="libero",
            tasks="libero_object:0",
            collect=_rep(_COLLECT, episodes=20),
            render=_rep(_RENDER, workers=2),
            probe=_rep(_PROBE, n_probes=400, probes_per_scene=5),
        ),  # fmt: skip
        train=TrainStage(
            run=_rep(TRAIN, model=_LIBERO_SMALL, steps=1500, batch_size=64), threads=1
        ),
        eval=EvalStage(
            harness=_rep(_HARNESS, episodes=3, workers=2),
            ablations=("no_context", "false_context"),
        ),
        preset="libero-cpu",
    ),
    # The paper's LIBERO configuration, for a GPU cluster (icwm run --preset libero-paper
    # --dry-run prints the plan): the 4 suites, the official LIBERO HDF5 demos (50 per
    # task; download them to data/libero first) replayed from the 8 training azimuths at
    # 224 px, Qwen2.5-VL-3B with FAST tokens (vocab 2048, scale 10), the paper's optimiser
    # (AdamW, peak lr 5e-5, cosine), demo segments as training context, 50 trials per task
    # x 14 views, the four context ablations on the unseen views.
    "libero-paper": PipelineConfig(
        out="runs/libero-paper",
        data=DataStage(
            env="libero",
            tasks="libero_spatial,libero_object,libero_goal,libero_10",
            collect=_rep(_COLLECT, episodes=50),
            render=_rep(_RENDER, image_size=224),
            libero_hdf5="data/libero/*/*_demo.hdf5",
        ),  # fmt: skip
        tokenizer=_rep(TOKENIZER, vocab_size=2048, scale=10.0, normalize="quantile"),
        train=TrainStage(
            run=_rep(
                TRAIN,
                model=ModelConfig(
                    backbone="qwen",
                    obs_mode="rgb",  # image_size: data.render's 224 (set by the pipeline)
                    n_context=5,
                    chunk=5,
                    max_action_tokens=64,
                    small=SmallBackboneConfig(clip_layout="separate"),
                    qwen=QwenConfig(path="Qwen/Qwen2.5-VL-3B-Instruct"),
                ),
                steps=30_000,
                batch_size=32,
                lr=5e-5,
                warmup_steps=1000,
                mixed_precision="bf16",
                data=_rep(TRAIN.data, context_source="segments"),
                num_workers=8,
                ckpt_every=2000,
            ),
            encoder_pretrain_steps=0,
        ),  # fmt: skip
        eval=EvalStage(harness=_rep(_HARNESS, episodes=50, execute_steps=0, workers=16)),
        preset="libero-paper",
    ),
}

# The science benchmark with the recipe that put ICWM ahead of MV in every seed
# (docs/science.md, "Teacher noise shaped like a camera error"): each camera setting's rig
# turned by its azimuth offset (40 training azimuths, every held-out one 8 deg from the
# nearest), every model estimating the query camera (azimuth, elevation, distance, fov;
# icwm from its clips, the others from the frame), and the policy trained on the rays of
# the true camera moved at random by about icwm's own error, so that a better estimate
# pays. Same data, steps and parameters for every model; the camera is a training target
# only, never an input.
_SCIENCE = PRESETS["science"]
PRESETS["science-camera"] = _rep(
    _SCIENCE,
    out="runs/science-camera",
    data=_rep(_SCIENCE.data, azimuth_offsets=(0.0, -7.0, 7.0, 3.5, -3.5)),
    train=_SCIENCE.train.replace(
        model=_SCIENCE.train.model.with_small(
            ray_estimate=True,
            ray_estimate_form="camera",
            ray_policy_input="noisy_camera",
            ray_truth_noise=0.05,
        )
    ),
    preset="science-camera",
)
# science-camera, and every icwm checkpoint read a second time with its clips' geometry
# ("icwm_geo", docs/science.md "The clips' geometry"): a TCP detector trained on the
# run's own demo frames and probe clips (re-recorded with keypoints) finds the tool in the
# clips, and the camera that explains its motion under the commands of the episode's whole
# probe pool (azimuth, elevation, and the distance through the detector's calibration)
# replaces the learned estimate's, which leans back into the trained range at new views.
# The pool is read twice, the second time without the clips whose motion misses the first
# reading's by over 3 times the median clip's: the detector puts about one clip in ten
# several pixels off where the camera is closer than any it trained on.
# The trained models are science-camera's own (the same stage hashes); mv, exp and
# exp_ray unchanged.
# To finish in an hour on 2 cores it trains mv, exp and icwm (add exp_ray, the ray-map
# oracle, with --train.variants mv exp exp_ray icwm), evaluates plain icwm on the main
# suite only (its ablations and shifts are icwm_geo's), and trains in two side processes
# on one thread each beside the evaluations (--train.jobs 2 --train.threads 1: the
# threads its checkpoints in docs/science.md were trained with). The held-out azimuths
# are evaluated on all 50 of the task's fixed initial states (the main suite's 10, then
# 40 more in a stage per model): every seed and model meets the same scenes and failures
# cluster by scene, so 10 scenes a view could not tell +15 points from +5
# (docs/science.md, "Fifty scenes per held-out view").
PRESETS["science-geometry"] = _rep(
    PRESETS["science-camera"],
    out="runs/science-geometry",
    train=PRESETS["science-camera"].train.replace(
        tcp_detector_steps=3000, variants=PAPER_VARIANTS, jobs=2, threads=1
    ),
    eval=_rep(
        PRESETS["science-camera"].eval,
        icwm_geo_reads="camera",
        icwm_geo_clips="pool",
        icwm_geo_outliers=3.0,
        icwm_plain_evals="main",
        heldout_episodes=50,
    ),
    preset="science-geometry",
)
register("run", PRESETS)  # names unique across commands (icwm.registry)
