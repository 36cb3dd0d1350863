"""TrainConfig: everything a training run depends on, saved as JSON in the run directory.

``config_to_dict`` / ``config_from_dict`` round-trip any nested frozen dataclass through
JSON (tuples come back as tuples), so a checkpoint can rebuild the exact model it holds.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal

from icwm.data.dataset import DatasetConfig
from icwm.errors import UserError
from icwm.hashing import hashed_if_set, not_hashed
from icwm.models.config import ModelConfig

MIXED_PRECISION = ("no", "bf16", "fp16")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig
    data: DatasetConfig
    tokenizer: str = not_hashed()  # directory of a fitted action tokenizer (icwm tokenizer fit)
    out: str = not_hashed()  # run directory: config.json, checkpoints/, tb/
    steps: int = 2000  # optimiser steps
    batch_size: int = 64  # global batch (split across processes)
    lr: float = 3e-4  # peak learning rate, reached at the end of warmup
    warmup_steps: int = 100
    min_lr_ratio: float = 0.0  # cosine floor as a fraction of the peak
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # max global grad norm; 0 disables clipping
    betas: tuple[float, float] = (0.9, 0.95)
    num_workers: int = not_hashed(0)  # DataLoader worker processes
    log_every: int = not_hashed(10)  # steps between TensorBoard / progress-bar updates
    ckpt_every: int = not_hashed(500)  # steps between checkpoints (the last step always saves one)
    keep_checkpoints: int = 2  # newest checkpoints kept on disk (older ones are deleted)
    seed: int = 0
    mixed_precision: Literal["no", "bf16", "fp16"] = "no"
    # accelerate trackers for the train/* scalars: TensorBoard in <out>/tb (default), and/or
    # Weights & Biases (needs `pip install wandb`; project "icwm", run named after <out>).
    log_with: Literal["tensorboard", "wandb", "tensorboard+wandb", "none"] = "tensorboard"
    # icwm only: rows of a batch that share a view share a pool of this many clips, each
    # encoded once (icwm.train.batches.SharedContextPool); 0: every row its own N clips, as
    # the paper. 8 with N=5 cuts the images per batch of 64 from 704 to at most 192.
    context_pool_per_view: int = 0
    # Random-crop augmentation (icwm.train.augment): every RGB training image is padded by
    # this many pixels (edge repeated) and cropped back at a random offset; 0: off. With a
    # frozen encoder the frames are then encoded every step instead of once.
    random_crop: int = hashed_if_set(0)
    # A pretrained RGB encoder (icwm train encoder) to start from; "": from scratch.
    encoder_init: str = not_hashed("")
    # Continue from <out>/checkpoints/latest if there is one (else start fresh). Without it a
    # run directory that already holds checkpoints is refused rather than overwritten.
    resume: bool = not_hashed(False)

    def __post_init__(self) -> None:
        if self.mixed_precision not in MIXED_PRECISION:
            raise UserError(
                f"mixed_precision={self.mixed_precision!r} is not one of {MIXED_PRECISION}"
            )
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise UserError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.warmup_steps < 0 or self.num_workers < 0 or self.grad_clip < 0:
            raise UserError("warmup_steps, num_workers and grad_clip must be >= 0")
        if self.random_crop < 0 or self.random_crop >= self.model.image_size:
            raise UserError(
                f"random_crop={self.random_crop} must be in [0, image_size="
                f"{self.model.image_size}) pixels"
            )
        if self.random_crop and self.model.obs_mode != "rgb":
            raise UserError("random_crop shifts images: model.obs_mode='rgb' only")
        small = self.model.small
        if self.random_crop and (
            small.ray_estimate_form == "camera" or small.ray_policy_input == "noisy_camera"
        ):
            raise UserError(
                "random_crop moves the ray map with the image, which no orbit camera's rays "
                "do: use it without ray_estimate_form='camera' and ray_policy_input="
                "'noisy_camera', or set random_crop=0"
            )
        if self.context_pool_per_view and self.context_pool_per_view < self.model.context_size:
            raise UserError(
                f"context_pool_per_view={self.context_pool_per_view} must be 0 or at least "
                f"the {self.model.context_size} clips a sample reads"
            )
        if not self.lr > 0:
            raise UserError(f"lr must be > 0, got {self.lr}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise UserError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        if self.model.small.freeze_image_encoder and not self.encoder_init:
            raise UserError(
                "model.freeze_image_encoder keeps the conv stem fixed: pass --encoder-init "
                "with a pretrained encoder (icwm train encoder), or unfreeze it"
            )

    def aligned(self) -> TrainConfig:
        """This config with the data fields that must agree with the model copied from it.

        The model config is the source of truth: the dataset draws as many clips as the
        variant reads (0 for mv / exp), of the model's clip length, chunk and observation
        mode, so ``--model.variant mv`` alone is enough to switch variants.
        """
        m = self.model
        data = dataclasses.replace(
            self.data,
            n_context=m.context_size,
            clip_steps=m.clip_steps,
            chunk=m.chunk,
            obs_mode=m.obs_mode,
        )
        return dataclasses.replace(self, data=data)


# Fields that may differ when resuming: they do not change what is computed.
RESUMABLE_CHANGES = frozenset(
    {"out", "resume", "num_workers", "log_every", "ckpt_every", "log_with"}
)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild dataclass ``cls`` from ``config_to_dict`` output; unknown keys are an error
    (a config from a newer or different version should not load silently). A class with a
    ``upgrade_dict(data) -> data`` classmethod first brings older saved shapes up to date
    (``ModelConfig``: the flat fields of checkpoints written before ``ModelConfig.small``)."""
    upgrade = getattr(cls, "upgrade_dict", None)  # a config that changed shape (ModelConfig)
    if upgrade is not None:
        data = upgrade(data)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        valid = sorted(names)
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}; valid: {valid}")
    return cls(**{k: _convert(hints[k], v) for k, v in data.items()})


def _convert(tp: Any, value: Any) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return config_from_dict(tp, value)
    if origin in (typing.Union, types.UnionType):
        # Prefer a tuple/dataclass member for list/dict JSON values, else keep the value.
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            if isinstance(value, list) and typing.get_origin(arg) is tuple:
                return _convert(arg, value)
            if isinstance(value, dict) and dataclasses.is_dataclass(arg):
                return _convert(arg, value)
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v) for v in value)
        return tuple(_convert(a, v) for a, v in zip(args, value, strict=True))
    return value


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted names of the fields where two configs of the same type differ."""
    out = []
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x) and dataclasses.is_dataclass(y):
            out += config_diff(x, y, f"{prefix}{f.name}.")
        elif x != y:
            out.append(f"{prefix}{f.name}")
    return out
