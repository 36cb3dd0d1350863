"""``icwm train``: build tokenizer, dataset and model from a TrainConfig and run the loop.

icwm train --preset cpu-small --data.path data/reach --tokenizer data/tok --out runs/icwm
icwm train --preset cpu-small ... --model.variant mv --out runs/mv
icwm train --preset cpu-small ... --resume                  # continue a killed run
accelerate launch -m icwm train --preset paper ...          # many GPUs
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from icwm.data.dataset import DatasetConfig
from icwm.errors import UserError
from icwm.models.config import ModelConfig, SmallBackboneConfig
from icwm.registry import register
from icwm.train.config import TrainConfig


def run_training(cfg: TrainConfig) -> Path:
    """Train (or resume) the run ``cfg.out``; returns the run directory."""
    from accelerate.utils import set_seed

    from icwm.data.dataset import DemoDataset, collate
    from icwm.models import build_model, with_instruction_vocab
    from icwm.tokenizers import load_tokenizer
    from icwm.train.loop import fit

    cfg = cfg.aligned()
    tokenizer = load_tokenizer(cfg.tokenizer)
    horizon = getattr(tokenizer, "time_horizon", cfg.model.chunk)
    if horizon != cfg.model.chunk:
        raise UserError(
            f"tokenizer {cfg.tokenizer} encodes chunks of {horizon} steps but "
            f"model.chunk={cfg.model.chunk}; refit the tokenizer or set --model.chunk {horizon}"
        )
    dataset = DemoDataset(cfg.data)
    # The instruction vocabulary is part of the architecture (embedding rows); it comes
    # from the data deterministically, so a resumed run rebuilds the same model.
    instructions = sorted(set(dataset.instructions.values()))
    cfg = dataclasses.replace(cfg, model=with_instruction_vocab(cfg.model, instructions))
    if cfg.model.obs_mode == "keypoints":
        # K is a property of the data (the tabletop has 9: the TCP and 8 objects).
        k = int(dataset[0]["query_obs"].shape[0])
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_keypoints=k))
    elif cfg.model.backbone == "small":  # its conv stem is built for image_size
        size = tuple(dataset[0]["query_obs"].shape[-2:])  # [3, H, W]
        if size != (cfg.model.image_size,) * 2:
            raise UserError(
                f"model.image_size={cfg.model.image_size} but {cfg.data.path} holds "
                f"{size[0]}x{size[1]} images; set --model.image-size {size[0]} (or re-render)"
            )
    set_seed(cfg.seed)  # python, numpy, torch (and cuda): model init is seeded
    model = build_model(cfg.model, tokenizer)
    if cfg.encoder_init:  # a resumed run then restores its own weights over these
        from icwm.train.pretrain import load_encoder_init

        load_encoder_init(model, cfg.encoder_init)
    psis = dataset.psis
    if cfg.model.small.freeze_image_encoder and not cfg.random_crop:
        # A frozen encoder's features of a frame never change: compute each one once, and
        # once per process (the pipeline trains mv, exp and icwm in one: FROZEN_FEATURES).
        # Random crops change the frames every step, so they are then encoded on the fly.
        from icwm.train.features import FeaturedDataset, FrozenFeatures, features_cache_key

        encoder = model.obs_encoder
        key = features_cache_key(cfg.data.path, encoder.backbone)
        features = FrozenFeatures.compute(dataset, encoder.frame_features, key)
        dataset = FeaturedDataset(dataset, features)  # by frame index, no pixel hashing
    # each sample's camera as a ray map (psi_key -> psi): exp_ray's input, the ray
    # estimate's training target
    reads_rays = cfg.model.backbone == "small" and cfg.model.small.ray_estimate
    if cfg.model.variant == "exp_ray" or reads_rays:
        from icwm.train.batches import RayMapCollate

        collate = RayMapCollate(collate, psis, cfg.model.image_size)
    return fit(cfg, model, dataset, collate, tokenizer)


def train(cfg: TrainConfig) -> None:
    """Train an mv / exp / icwm policy (see ``--preset``: paper, cpu-small, cpu-medium)."""
    run_dir = run_training(cfg)
    print(f"run directory: {run_dir} (checkpoints in {run_dir / 'checkpoints'})")


PRESETS: dict[str, TrainConfig] = {
    # The paper's recipe: Qwen2.5-VL-3B + FAST, chunk 5, N=5, AdamW wd 1e-4, peak lr 5e-5
    # after a 50k-step warmup, cosine decay, 8 GPUs. The paper does not state the total
    # number of steps or the batch size; 150k steps and a global batch of 64 are our choice.
    "paper": TrainConfig(
        model=ModelConfig(
            variant="icwm",
            backbone="qwen",
            obs_mode="rgb",
            image_size=224,
            n_context=5,
            chunk=5,
            small=SmallBackboneConfig(clip_layout="separate"),
        ),
        data=DatasetConfig(path="data/libero", obs_mode="rgb", n_context=5, chunk=5),
        tokenizer="data/tokenizer",
        out="runs/paper-icwm",
        steps=150_000,
        batch_size=64,
        lr=5e-5,
        warmup_steps=50_000,
        weight_decay=1e-4,
        grad_clip=1.0,
        betas=(0.9, 0.95),
        num_workers=8,
        log_every=50,
        ckpt_every=5_000,
        mixed_precision="bf16",
    ),
    # Keypoints observations, fused clip tokens, 4-layer transformer, batch 256: the setting
    # that left the no-information plateau after ~200 steps on this CPU (MISSION.md).
    "cpu-small": TrainConfig(
        model=ModelConfig(
            variant="icwm",
            obs_mode="keypoints",
            small=SmallBackboneConfig(clip_layout="fused", d_model=128, n_layer=4),
        ),
        # in_memory: keypoints are small, and reading 2N+1 frames per sample from zarr
        # otherwise costs more than the model step (measured: ~30 ms/sample, shared cores).
        data=DatasetConfig(path="data/reach", obs_mode="keypoints", in_memory=True),
        tokenizer="data/tokenizer",
        out="runs/cpu-small-icwm",
        steps=1_500,
        batch_size=256,
        lr=1e-3,
        warmup_steps=100,
        log_every=10,
        ckpt_every=250,
    ),
    # 64 px images through the conv + spatial-softmax encoder, 2-layer transformer, batch
    # 64: pixel ICWM left the plateau after ~190 steps and converged in ~5 CPU minutes.
    "cpu-medium": TrainConfig(
        model=ModelConfig(
            variant="icwm",
            obs_mode="rgb",
            image_size=64,
            small=SmallBackboneConfig(clip_layout="fused", d_model=128, n_layer=2),
        ),
        data=DatasetConfig(path="data/reach", obs_mode="rgb", in_memory=True),
        tokenizer="data/tokenizer",
        out="runs/cpu-medium-icwm",
        steps=3_000,
        batch_size=64,
        lr=1e-3,
        warmup_steps=100,
        num_workers=1,
        log_every=10,
        ckpt_every=500,
    ),
}
register("train", PRESETS)  # names unique across commands (icwm.registry)
