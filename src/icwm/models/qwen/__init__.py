"""The Qwen2.5-VL backbone of icwm (the paper's model): FAST action tokens as added special
tokens, the ICWM sequence as one chat conversation with 2N+1 images, constrained greedy
decoding with a reusable context key/value prefix.

``build_qwen_model(model_cfg, action_tokenizer)`` is what ``icwm.models.build_model`` calls
for ``backbone="qwen"``. Needs ``pip install -e '.[qwen]'`` (transformers >= 5, peft).
"""

from __future__ import annotations

from typing import Any

from icwm.models.qwen.config import QwenConfig

__all__ = ["QwenConfig", "build_qwen_model"]


def build_qwen_model(model_cfg: Any, tokenizer: Any, qwen_cfg: QwenConfig | None = None):
    """A QwenActionModel for ``model_cfg`` (an icwm ModelConfig) and the action tokenizer.

    The Qwen settings come from ``qwen_cfg``, else ``model_cfg.qwen`` if the ModelConfig has
    that field, else defaults; the checkpoint directory from ``model_cfg.qwen_path`` (or
    ``QwenConfig.path``).
    """
    import transformers

    if int(transformers.__version__.split(".")[0]) < 5:
        raise ImportError(
            f"the qwen backbone needs transformers >= 5 (found {transformers.__version__})"
        )
    from icwm.models.qwen.loading import apply_training_hooks, load_backbone
    from icwm.models.qwen.model import QwenActionModel

    qcfg = qwen_cfg or getattr(model_cfg, "qwen", None) or QwenConfig()
    if getattr(model_cfg, "obs_mode", "rgb") != "rgb":
        raise ValueError(
            f"the qwen backbone reads images: ModelConfig.obs_mode must be 'rgb', "
            f"got {model_cfg.obs_mode!r}"
        )
    path = getattr(model_cfg, "qwen_path", None) or qcfg.path
    backbone, hf_tokenizer, vocab, spec = load_backbone(qcfg, path, tokenizer.vocab_size)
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
    )
