"""A tiny randomly initialised Qwen2.5-VL checkpoint, written to a local directory in the
layout of a real one (config.json + weights, tokenizer files with the chat template,
preprocessor_config.json), so tests and ``bench_qwen_gpu.py --tiny`` exercise exactly the
loading code a user with a copy of Qwen2.5-VL-3B-Instruct runs.

Also builds a randomly initialised model config of the published 3B shape (no download).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from icwm.models.qwen.config import (
    QWEN25_VL_3B_SPECIAL_IDS,
    QWEN25_VL_3B_TEXT,
    QWEN25_VL_3B_VISION,
)

SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
# Qwen2.5-VL's conversation format (system/user/assistant turns between <|im_start|> and
# <|im_end|>, an image as <|vision_start|><|image_pad|><|vision_end|>), written for the test.
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "<|im_start|>{{ message['role'] }}\n"
    "{%- if message['content'] is string -%}{{ '\n' + message['content'] }}"
    "{%- else -%}{{ '\n' }}{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' -%}<|vision_start|><|image_pad|><|vision_end|>"
    "{%- elif part['type'] == 'text' -%}{{ part['text'] }}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}<|im_end|>{{ '\n' }}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}<|im_start|>assistant{{ '\n' }}{%- endif -%}"
)
_CORPUS = (
    "system user assistant You are a robot policy. Answer with action tokens.",
    "Interaction clips of this setup: Clip start action end Current view: Task:",
    "pick up the black bowl and place it on the plate; put the red block in the basket",
    "Camera azimuth 30.0 degrees, elevation 35.0 degrees. [no image] +0.12 -0.50 0123456789",
)


def build_tiny_tokenizer():
    """A byte-level BPE with Qwen's special tokens and chat template (any text encodes)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=360,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    bpe.train_from_iterator(_CORPUS, trainer)
    tok = PreTrainedTokenizerFast(
        tokenizer_object=bpe, eos_token="<|im_end|>", pad_token="<|endoftext|>"
    )
    tok.chat_template = CHAT_TEMPLATE
    return tok


def tiny_model_config(tokenizer, hidden: int = 64, layers: int = 2, vision_depth: int = 2):
    """A Qwen2_5_VLConfig a few layers deep whose special ids match ``tokenizer``."""
    from transformers import Qwen2_5_VLConfig

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    heads = 4
    half_head = hidden // heads // 2  # M-RoPE splits head_dim / 2 into (t, h, w) sections
    t_sec = half_head // 4
    h_sec = (half_head - t_sec) // 2
    return Qwen2_5_VLConfig(
        text_config={
            "vocab_size": len(tokenizer),
            "hidden_size": hidden,
            "intermediate_size": 2 * hidden,
            "num_hidden_layers": layers,
            "num_attention_heads": heads,
            "num_key_value_heads": 2,
            "max_position_embeddings": 8192,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 1e6,
                "mrope_section": [t_sec, h_sec, half_head - t_sec - h_sec],
            },
            "bos_token_id": ids["<|endoftext|>"],
            "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"],
            "tie_word_embeddings": True,
        },
        vision_config={
            "depth": vision_depth,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "out_hidden_size": hidden,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 56,
            "fullatt_block_indexes": [vision_depth - 1],
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )


def qwen25_vl_3b_config():
    """The published Qwen2.5-VL-3B shape (3.75B parameters with the vision tower)."""
    from transformers import Qwen2_5_VLConfig

    return Qwen2_5_VLConfig(
        text_config=dict(QWEN25_VL_3B_TEXT),
        vision_config=dict(QWEN25_VL_3B_VISION),
        tie_word_embeddings=True,
        **QWEN25_VL_3B_SPECIAL_IDS,
    )


def write_tiny_checkpoint(directory: str | os.PathLike, seed: int = 0, **shape: int) -> Path:
    """Write a tiny random Qwen2.5-VL checkpoint to ``directory`` (atomically) and return it."""
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tiny_tokenizer()
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(tiny_model_config(tokenizer, **shape))
    image_processor = Qwen2VLImageProcessorPil()
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        model.save_pretrained(tmp)
        tokenizer.save_pretrained(tmp)
        image_processor.save_pretrained(tmp)
        if directory.exists():
            shutil.rmtree(directory)
        os.replace(tmp, directory)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return directory
