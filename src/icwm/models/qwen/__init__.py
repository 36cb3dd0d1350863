"""The Qwen2.5-VL backbone of icwm (the paper's model): FAST action tokens as added special
tokens, the ICWM sequence as one chat conversation with 2N+1 images, constrained greedy
decoding with a reusable context key/value prefix.

``build_qwen_model(model_cfg, action_tokenizer)`` is what ``icwm.models.build_model`` calls
for ``backbone="qwen"``. Needs ``pip install -e '.[qwen]'`` (transformers >= 5, peft).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from icwm.models.qwen.config import QwenConfig

__all__ = ["QwenConfig", "build_qwen_model"]


def build_qwen_model(model_cfg: Any, tokenizer: Any, qwen_cfg: QwenConfig | None = None):
    """A QwenActionModel for ``model_cfg`` (an icwm ModelConfig) and the action tokenizer.

    The Qwen settings come from ``qwen_cfg``, else ``model_cfg.qwen``; the checkpoint
    directory from their ``path`` (``model_cfg.qwen.path`` where ``qwen_cfg`` has none); an
    image_size of 0 means ``model_cfg.image_size``.
    """
    _check_transformers()
    from icwm.models.qwen.loading import load_backbone

    _check_obs_mode(model_cfg)
    qcfg = qwen_cfg or model_cfg.qwen
    if not qcfg.path and model_cfg.qwen.path:
        qcfg = dataclasses.replace(qcfg, path=model_cfg.qwen.path)
    qcfg = resolve_image_size(qcfg, model_cfg)
    backbone, hf_tokenizer, spec = load_backbone(qcfg, qcfg.path)
    return assemble_qwen_model(backbone, hf_tokenizer, spec, tokenizer, model_cfg, qcfg)


def assemble_qwen_model(
    backbone: Any, hf_tokenizer: Any, spec: Any, tokenizer: Any, model_cfg: Any, qcfg: QwenConfig
):
    """The QwenActionModel around an already built Qwen2.5-VL (``backbone``) and its HF
    tokenizer: adds the action tokens, applies the training hooks."""
    from icwm.models.qwen.loading import add_action_vocab, apply_training_hooks
    from icwm.models.qwen.model import QwenActionModel

    _check_obs_mode(model_cfg)
    qcfg = resolve_image_size(qcfg, model_cfg)
    from icwm.models.qwen.raymap import RAY_TOKEN

    extra = (RAY_TOKEN,) if model_cfg.variant == "exp_ray" else ()
    vocab = add_action_vocab(backbone, hf_tokenizer, tokenizer.vocab_size, extra)
    backbone = apply_training_hooks(backbone, qcfg, vocab)
    return QwenActionModel(
        backbone=backbone,
        tokenizer=hf_tokenizer,
        vocab=vocab,
        spec=spec,
        action_tokenizer=tokenizer,
        variant=model_cfg.variant,
        qcfg=qcfg,
        max_context=getattr(model_cfg, "max_context", 16),
        max_action_tokens=getattr(model_cfg, "max_action_tokens", 64),
        # The ModelConfig as built (with these Qwen settings), what a checkpoint restores.
        cfg=dataclasses.replace(model_cfg, qwen=qcfg),
    )


def _check_obs_mode(model_cfg: Any) -> None:
    if getattr(model_cfg, "obs_mode", "rgb") != "rgb":
        raise ValueError(
            f"the qwen backbone reads images: ModelConfig.obs_mode must be 'rgb', "
            f"got {model_cfg.obs_mode!r}"
        )


def resolve_image_size(qcfg: QwenConfig, model_cfg: Any) -> QwenConfig:
    """``qcfg`` with image_size 0 replaced by the ModelConfig's (a multiple of 28)."""
    if qcfg.image_size:
        return qcfg
    size = getattr(model_cfg, "image_size", 224)
    if size % 28:
        raise ValueError(
            f"ModelConfig.image_size={size}: the qwen backbone needs a multiple of 28 "
            "(patch 14 x merge 2), e.g. 224 as in the paper, or set model.qwen.image_size "
            "(the env's images are then resized to it)"
        )
    return dataclasses.replace(qcfg, image_size=size)


def _check_transformers() -> None:
    import transformers

    if int(transformers.__version__.split(".")[0]) < 5:
        raise ImportError(
            f"the qwen backbone needs transformers >= 5 (found {transformers.__version__})"
        )
