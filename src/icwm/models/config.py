"""ModelConfig: one frozen value that fixes the architecture of an action model.

The trainer, evaluator and server rebuild a model from this config alone (it is saved with
every run), so everything that shapes parameters lives here. Fields both backbones read
(the variant, the observation format, the context and action-chunk sizes) are
``ModelConfig``'s own; each backbone's settings are a sub-config, as openpi's per-model
configs: ``small`` (``SmallBackboneConfig``: width, depth, encoders, instruction vocabulary)
and ``qwen`` (``QwenConfig``: checkpoint path, LoRA, dtype, ...). On the CLI they are
``--model.small.d-model 64`` and ``--model.qwen.lora-rank 16``.

Compatibility for one release: the old flat names (``ModelConfig(d_model=64)``,
``dataclasses.replace(cfg, qwen_path=...)``, ``cfg.d_model``, ``--model.d-model``) still
work with a DeprecationWarning (or a stderr line on the CLI), and a checkpoint's flat
``config.json`` loads through ``ModelConfig.upgrade_dict``.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import sys
import warnings
from typing import Any, Literal, get_args

from icwm.errors import check_fields
from icwm.models.qwen.config import QwenConfig
from icwm.models.small_config import (
    CLIP_LAYOUTS,
    CONTEXT_ATTENTIONS,
    DEFAULT_INSTRUCTION_VOCAB,
    SmallBackboneConfig,
)
from icwm.types import OBS_MODES, ObsMode

__all__ = [
    "BACKBONES",
    "CLIP_LAYOUTS",
    "CONTEXT_ATTENTIONS",
    "DEFAULT_INSTRUCTION_VOCAB",
    "OBS_MODES",
    "VARIANTS",
    "ModelConfig",
    "QwenConfig",
    "SmallBackboneConfig",
    "rewrite_legacy_flags",
    "with_instruction_vocab",
]

# The choice sets of the fields below (tyro lists them in --help; __post_init__ names them).
Variant = Literal["mv", "exp", "exp_ray", "icwm"]
Backbone = Literal["small", "qwen"]
VARIANTS, BACKBONES = get_args(Variant), get_args(Backbone)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    # exp_ray: MV plus the true camera's Plücker ray map (icwm.envs.raymap) read by the
    # observation encoder (small: see ObsEncoder; qwen: one ray token, icwm.models.qwen.raymap);
    # no context and no camera words.
    variant: Variant = "icwm"
    backbone: Backbone = "small"
    obs_mode: ObsMode = "keypoints"
    image_size: int = 64  # rgb: square H = W of the input images
    n_keypoints: int = 4  # keypoints: K points [K, 2] per observation

    # Context.
    n_context: int = 5  # N clips per sample (ignored by mv, which always has 0)
    max_context: int = 16  # most clips per training sample (no parameter depends on N)
    clip_steps: int = 5  # Kc actions per clip

    chunk: int = 5  # T actions predicted per step
    max_action_tokens: int = 48  # longest action-token sequence (end token excluded)
    use_proprio: bool = False  # off by default: proprio + one image reveals the azimuth
    proprio_dim: int = 8

    # The small CPU backbone's architecture (icwm.models.small), e.g. --model.small.d-model.
    small: SmallBackboneConfig = SmallBackboneConfig()
    # The Qwen2.5-VL backbone's settings (path, LoRA rank, dtype, frozen vision tower,
    # gradient checkpointing, image size, ...; icwm.models.qwen), e.g.
    # --model.qwen.lora-rank 16; saved with the run, restored by load_model.
    qwen: QwenConfig = QwenConfig()

    def __post_init__(self) -> None:
        check_fields(
            self,
            {"variant": VARIANTS, "backbone": BACKBONES, "obs_mode": OBS_MODES},
            positive=("image_size", "n_keypoints", "max_context", "clip_steps", "chunk",
                      "max_action_tokens", "proprio_dim"),
        )  # fmt: skip
        if not 0 <= self.n_context <= self.max_context:
            raise ValueError(
                f"ModelConfig.n_context={self.n_context} must be in [0, max_context="
                f"{self.max_context}]"
            )
        for name, cls in (("small", SmallBackboneConfig), ("qwen", QwenConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"ModelConfig.{name} must be a {cls.__name__}")
        small = self.small
        if small.freeze_image_encoder and self.obs_mode != "rgb":
            raise ValueError("freeze_image_encoder freezes the RGB conv stem: obs_mode='rgb' only")
        if (
            self.backbone == "small"
            and self.obs_mode == "rgb"
            and self.image_size < 2 ** len(small.conv_channels)
        ):
            raise ValueError(
                f"image_size={self.image_size} too small for {len(small.conv_channels)} conv layers"
            )

    @property
    def image_tokens(self) -> int:
        """Transformer tokens per observation (small backbone)."""
        if self.obs_mode == "keypoints" and self.small.keypoint_tokens:
            return self.n_keypoints
        return self.small.tokens_per_image

    @property
    def context_size(self) -> int:
        """Clips per sample for this variant: mv, exp and exp_ray see none."""
        return self.n_context if self.variant == "icwm" else 0

    @property
    def estimates_rays(self) -> bool:
        """Whether the model predicts its camera's per-keypoint rays (the small backbone's
        ``ray_estimate``; exp_ray reads the true ones and builds no estimator)."""
        return self.backbone == "small" and self.small.ray_estimate and self.variant != "exp_ray"

    def with_small(self, **changes: Any) -> ModelConfig:
        """This config with ``changes`` to its small backbone's settings."""
        return dataclasses.replace(self, small=dataclasses.replace(self.small, **changes))

    def with_qwen(self, **changes: Any) -> ModelConfig:
        """This config with ``changes`` to its Qwen settings."""
        return dataclasses.replace(self, qwen=dataclasses.replace(self.qwen, **changes))

    @classmethod
    def upgrade_dict(cls, data: dict[str, Any]) -> dict[str, Any]:
        """A saved ModelConfig dict (``dataclasses.asdict``) in today's shape: the flat
        fields of configs saved before ``small`` existed move into ``small``, ``qwen_path``
        into ``qwen.path``. Today's dicts come back unchanged."""
        return _nest_legacy(dict(data), as_dicts=True)


# Old flat name -> (sub-config, its field). One release of compatibility.
_SMALL_FIELDS = tuple(f.name for f in dataclasses.fields(SmallBackboneConfig))
LEGACY_FIELDS: dict[str, tuple[str, str]] = {n: ("small", n) for n in _SMALL_FIELDS}
LEGACY_FIELDS["qwen_path"] = ("qwen", "path")
_SUB_TYPES = {"small": SmallBackboneConfig, "qwen": QwenConfig}


def _nest_legacy(kwargs: dict[str, Any], as_dicts: bool = False) -> dict[str, Any]:
    """Move flat legacy keys of ``kwargs`` into their sub-configs (instances, or dicts of
    a saved config where ``as_dicts``)."""
    moved: dict[str, dict[str, Any]] = {}
    for name in [k for k in kwargs if k in LEGACY_FIELDS]:
        sub, field = LEGACY_FIELDS[name]
        value = kwargs.pop(name)
        if name == "qwen_path" and value is None:
            continue  # the old default; qwen.path decides
        moved.setdefault(sub, {})[field] = value
    for sub, changes in moved.items():
        current = kwargs.get(sub)
        if isinstance(current, dict) or (current is None and as_dicts):
            kwargs[sub] = {**(current or {}), **changes}
        else:
            kwargs[sub] = dataclasses.replace(current or _SUB_TYPES[sub](), **changes)
    return kwargs


_dataclass_init = ModelConfig.__init__


@functools.wraps(_dataclass_init)
def _init(self: ModelConfig, *args: Any, **kwargs: Any) -> None:
    flat = sorted(k for k in kwargs if k in LEGACY_FIELDS)
    if flat:
        new = ", ".join(".".join(LEGACY_FIELDS[k]) for k in flat)
        warnings.warn(
            f"ModelConfig({', '.join(flat)}=...) is deprecated: these settings moved to "
            f"ModelConfig.{new} (e.g. ModelConfig(small=SmallBackboneConfig(d_model=64)))",
            DeprecationWarning,
            stacklevel=2,
        )
        kwargs = _nest_legacy(kwargs)
    _dataclass_init(self, *args, **kwargs)


ModelConfig.__init__ = _init  # type: ignore[method-assign]


def _legacy_property(name: str) -> property:
    sub, field = LEGACY_FIELDS[name]

    def get(self: ModelConfig) -> Any:
        warnings.warn(
            f"ModelConfig.{name} is deprecated: read ModelConfig.{sub}.{field}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(getattr(self, sub), field)

    return property(get, doc=f"Deprecated alias of ``{sub}.{field}``.")


for _name in LEGACY_FIELDS:
    setattr(ModelConfig, _name, _legacy_property(_name))

# --model.d-model, --train.model.no-freeze-image-encoder, --model.qwen-path=... (old flags)
_FLAG = re.compile(r"^--((?:[\w-]+\.)*model\.)(no-|no_)?([\w-]+)(=.*)?$")


def rewrite_legacy_flags(argv: list[str]) -> list[str]:
    """``argv`` with each old flat model flag renamed to its sub-config's, saying so on
    stderr (``--model.d-model`` -> ``--model.small.d-model``, ``--model.qwen-path`` ->
    ``--model.qwen.path``); other arguments unchanged."""
    out = []
    for arg in argv:
        m = _FLAG.match(arg)
        name = m and m.group(3).replace("-", "_")
        if not m or name not in LEGACY_FIELDS:
            out.append(arg)
            continue
        sub, field = LEGACY_FIELDS[name]
        spelled = field if "_" in m.group(3) else field.replace("_", "-")
        new = f"--{m.group(1)}{sub}.{m.group(2) or ''}{spelled}{m.group(4) or ''}"
        flag = new.split("=", 1)[0]
        print(
            f"icwm: {arg.split('=', 1)[0]} is deprecated and will be removed; use {flag}",
            file=sys.stderr,
        )
        out.append(new)
    return out


def with_instruction_vocab(cfg: ModelConfig, instructions: list[str]) -> ModelConfig:
    """``cfg`` with its small backbone's vocabulary extended by the words of
    ``instructions`` (sorted)."""
    from icwm.models.text import words_of

    words = set(cfg.small.instruction_vocab)
    for text in instructions:
        words.update(w for w in words_of(text) if not _is_number(w))
    return cfg.with_small(instruction_vocab=tuple(sorted(words)))


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True
