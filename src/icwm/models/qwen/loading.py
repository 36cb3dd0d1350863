"""Load Qwen2.5-VL from a local directory and prepare it for ICWM training.

What a directory must hold (a copy of Qwen2.5-VL-3B-Instruct does): ``config.json`` and
the weights, the tokenizer files with a chat template (``tokenizer_config.json`` /
``chat_template.jinja`` / ``chat_template.json``), and ``preprocessor_config.json``.
Nothing is fetched from a hub (``local_files_only``).

Training hooks (all in ``QwenConfig``): the dtype (bf16 on GPUs), gradient checkpointing
(non-reentrant, so it composes with LoRA and FSDP), LoRA on the language model's
projections via ``peft`` with the new action-token rows trainable, and an optionally frozen
vision tower. Multi-GPU runs go through ``accelerate`` (see docs/qwen.md).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from icwm.models.qwen.config import QwenConfig
from icwm.models.qwen.sequence import PatchSpec
from icwm.models.qwen.vocab import ActionVocab, add_action_tokens, resize_for_vocab

_DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}


def check_checkpoint_dir(path: str | None) -> Path:
    if not path:
        raise ValueError(
            "the qwen backbone needs a local Qwen2.5-VL directory: set ModelConfig.qwen.path "
            "(--model.qwen.path), e.g. to a copy of Qwen2.5-VL-3B-Instruct; no hub downloads"
        )
    directory = Path(path).expanduser()
    missing = [
        n for n in ("config.json", "preprocessor_config.json") if not (directory / n).is_file()
    ]
    if not directory.is_dir() or missing:
        raise FileNotFoundError(
            f"{directory} is not a Qwen2.5-VL checkpoint directory (missing: "
            f"{', '.join(missing) if directory.is_dir() else 'the directory itself'})"
        )
    model_type = json.loads((directory / "config.json").read_text()).get("model_type")
    if model_type != "qwen2_5_vl":
        raise ValueError(f"{directory}/config.json has model_type {model_type!r}, not 'qwen2_5_vl'")
    return directory


def load_tokenizer(directory: Path) -> Any:
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(directory, local_files_only=True)
    if not getattr(tokenizer, "chat_template", None):
        # Older copies keep the template only in the processor's chat_template.json.
        file = directory / "chat_template.json"
        if not file.is_file():
            raise ValueError(f"{directory} has no chat template (tokenizer or chat_template.json)")
        tokenizer.chat_template = json.loads(file.read_text())["chat_template"]
    return tokenizer


def load_patch_spec(directory: Path) -> PatchSpec:
    # The PIL image processor reads the same preprocessor_config.json without torchvision.
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    return PatchSpec.from_image_processor(
        Qwen2VLImageProcessorPil.from_pretrained(directory, local_files_only=True)
    )


def load_backbone(qcfg: QwenConfig, path: str | None) -> tuple[Any, Any, PatchSpec]:
    """(model, tokenizer, patch spec) from a local checkpoint directory."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    directory = check_checkpoint_dir(path)
    tokenizer = load_tokenizer(directory)
    spec = load_patch_spec(directory)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        directory,
        dtype=_DTYPES[qcfg.dtype],
        attn_implementation=qcfg.attn_implementation,
        local_files_only=True,
    )
    return model, tokenizer, spec


def add_action_vocab(
    model: Any, tokenizer: Any, action_vocab_size: int, extra_tokens: tuple[str, ...] = ()
) -> ActionVocab:
    """Add the action tokens (then ``extra_tokens``, e.g. EXP-ray's placeholder) to
    ``tokenizer`` and grow ``model``'s embeddings for them."""
    image_id = tokenizer.convert_tokens_to_ids("<|image_pad|>")
    if image_id != model.config.image_token_id:
        raise ValueError(
            f"tokenizer's <|image_pad|> is id {image_id} but the model expects "
            f"{model.config.image_token_id}: tokenizer and weights come from different models"
        )
    vocab = add_action_tokens(tokenizer, action_vocab_size)
    if extra_tokens:
        tokenizer.add_tokens(list(extra_tokens), special_tokens=True)
    resize_for_vocab(model, len(tokenizer))
    return vocab


def apply_training_hooks(model: Any, qcfg: QwenConfig, vocab: ActionVocab) -> Any:
    """Gradient checkpointing, frozen vision tower, LoRA. Returns the module to train (the
    same HF model: peft injects its layers in place)."""
    if qcfg.gradient_checkpointing:
        # Non-reentrant checkpointing works with frozen inputs (LoRA) and FSDP.
        kwargs = {"use_reentrant": False}
        if hasattr(model, "activation_checkpointing_enable"):  # the newer transformers name
            model.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
        else:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)
        model.config.use_cache = False
    if qcfg.lora_rank > 0:
        model = _apply_lora(model, qcfg, vocab)
    if qcfg.freeze_vision:
        for p in model.model.visual.parameters():
            p.requires_grad_(False)
    return model


def _apply_lora(model: Any, qcfg: QwenConfig, vocab: ActionVocab) -> Any:
    from peft import LoraConfig, get_peft_model

    # Only the language model's projections: the vision MLP has layers of the same names.
    targets = "|".join(qcfg.lora_targets)
    new_rows = [*vocab.token_ids.tolist(), vocab.end_id]
    config = LoraConfig(
        r=qcfg.lora_rank,
        lora_alpha=qcfg.lora_alpha,
        lora_dropout=qcfg.lora_dropout,
        target_modules=rf".*language_model.*\.({targets})",
        # The added action tokens start untrained: train exactly their embedding rows (and,
        # tied, their output rows) instead of the whole 150k-row matrix.
        trainable_token_indices={"embed_tokens": new_rows},
        bias="none",
    )
    peft_model = get_peft_model(model, config)
    # Keep the HF model (now holding LoRA layers) as the module: the ICWM wrapper calls its
    # submodules directly; the PeftModel shell is only needed to save adapters separately.
    return peft_model.base_model.model


def count_parameters(model: torch.nn.Module) -> tuple[int, int]:
    """(trainable, total) parameter counts."""
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return trainable, total
