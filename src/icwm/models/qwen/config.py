"""QwenConfig: the Qwen2.5-VL backbone's settings, and the published 3B shape.

Importing this module does not import transformers, so ``icwm.models.config`` (and the CLI's
help) can refer to ``QwenConfig`` without paying for it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from icwm.errors import check_fields

DTYPES = ("bfloat16", "float16", "float32")
ATTENTIONS = ("sdpa", "eager", "flash_attention_2")
CLIP_ACTION_FORMATS = ("tokens", "text")
NO_IMAGE_MODES = ("placeholder", "blank")
CLIP_WINDOWS = ("causal", "parallel")
LORA_TARGETS_LM = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")

ACTION_TOKEN = "<robot_action_{}>"  # FAST id k -> this added special token
ACTION_END_TOKEN = "<robot_action_end>"  # closes the assistant's action tokens


@dataclasses.dataclass(frozen=True)
class QwenConfig:
    """How the Qwen2.5-VL backbone is loaded, trained and prompted.

    The paper: Qwen2.5-VL-3B-Instruct, full fine-tuning, images 224 px, FAST action tokens.
    """

    # A local directory holding a Qwen2.5-VL checkpoint (config.json, weights, tokenizer,
    # preprocessor_config.json), e.g. a copy of Qwen2.5-VL-3B-Instruct. No hub access.
    path: str | None = None
    # Square side fed to the vision tower (a multiple of 28; the paper: 224). 0: the
    # ModelConfig's image_size (the env's), which must then be a multiple of 28.
    image_size: int = 0
    dtype: Literal["bfloat16", "float16", "float32"] = "bfloat16"
    attn_implementation: Literal["sdpa", "eager", "flash_attention_2"] = "sdpa"
    gradient_checkpointing: bool = False
    # LoRA on the language model's projections (0 = full fine-tuning, the paper's choice).
    lora_rank: int = 0
    lora_alpha: int = 32
    lora_dropout: float = 0.05
    lora_targets: tuple[str, ...] = LORA_TARGETS_LM
    freeze_vision: bool = False  # keep the vision tower fixed (saves memory)
    # How a context clip's action appears in the prompt: FAST tokens (the paper) or
    # rounded numbers as text (works for any clip length).
    clip_actions: Literal["tokens", "text"] = "tokens"
    # The w/o-images ablation: drop clip images and say so in text ("placeholder"), or feed
    # black images of the same size ("blank", same token count as the full context).
    no_images: Literal["placeholder", "blank"] = "placeholder"
    system_prompt: str = "You are a robot policy. Answer with action tokens."
    # How the context clips are laid out. "causal": one causal sequence (each clip sees the
    # clips before it). "parallel": every clip starts at the same M-RoPE position after the
    # preamble and sees only the preamble and itself; the query follows and sees all. Each
    # pool clip's key/values are then computed once and any N are concatenated (training
    # uses the same mask and positions). Needs sdpa or eager attention.
    clip_windows: Literal["causal", "parallel"] = "causal"

    def __post_init__(self) -> None:
        check_fields(
            self,
            {"dtype": DTYPES, "attn_implementation": ATTENTIONS,
             "clip_actions": CLIP_ACTION_FORMATS, "no_images": NO_IMAGE_MODES,
             "clip_windows": CLIP_WINDOWS},
        )  # fmt: skip
        if self.image_size != 0 and (self.image_size < 28 or self.image_size % 28):
            raise ValueError(
                f"QwenConfig.image_size={self.image_size} must be a positive multiple of 28 "
                "(patch 14 x merge 2), e.g. 224, or 0 for the ModelConfig's image_size"
            )
        if self.clip_windows == "parallel" and self.attn_implementation == "flash_attention_2":
            raise ValueError(
                "QwenConfig.clip_windows='parallel' needs a custom attention mask: use "
                "attn_implementation 'sdpa' or 'eager', not 'flash_attention_2'"
            )
        if self.lora_rank < 0:
            raise ValueError(f"QwenConfig.lora_rank must be >= 0, got {self.lora_rank}")
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"QwenConfig.lora_dropout must be in [0, 1), got {self.lora_dropout}")


# Published Qwen2.5-VL-3B-Instruct dimensions (its config.json), for building a randomly
# initialised model of the same shape without downloading anything.
QWEN25_VL_3B_TEXT: dict[str, Any] = {
    "vocab_size": 151936,
    "hidden_size": 2048,
    "intermediate_size": 11008,
    "num_hidden_layers": 36,
    "num_attention_heads": 16,
    "num_key_value_heads": 2,
    "hidden_act": "silu",
    "max_position_embeddings": 128000,
    "rms_norm_eps": 1e-6,
    "rope_parameters": {"rope_type": "default", "rope_theta": 1e6, "mrope_section": [16, 24, 24]},
    "bos_token_id": 151643,
    "eos_token_id": 151645,
    "tie_word_embeddings": True,
}
QWEN25_VL_3B_VISION: dict[str, Any] = {
    "depth": 32,
    "hidden_size": 1280,
    "intermediate_size": 3420,
    "num_heads": 16,
    "out_hidden_size": 2048,
    "patch_size": 14,
    "spatial_merge_size": 2,
    "temporal_patch_size": 2,
    "window_size": 112,
    "fullatt_block_indexes": [7, 15, 23, 31],
    "tokens_per_second": 2,
    "hidden_act": "silu",
}
QWEN25_VL_3B_SPECIAL_IDS: dict[str, int] = {
    "image_token_id": 151655,
    "video_token_id": 151656,
    "vision_start_token_id": 151652,
    "vision_end_token_id": 151653,
}
