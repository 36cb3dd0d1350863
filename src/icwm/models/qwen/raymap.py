"""EXP-ray on the Qwen2.5-VL backbone: each image's camera ray map as one extra token.

A small conv net turns an image's Plücker ray map [6, H, W] (``icwm.envs.raymap``) into
one embedding of the language model's width; it replaces the embedding of a placeholder
token ``RAY_TOKEN`` that the prompt puts right after that image. The last layer starts at
zero, so at initialisation the ray token is the placeholder's own embedding and the
pretrained backbone sees an ordinary token; training then writes the geometry into it.

``QwenActionModel`` owns one ``RayMapToken`` for variant ``exp_ray``: ``PromptBuilder``
puts ``RAY_TOKEN`` (an added special token, registered by ``build_qwen_model``) right after
the query image and writes no camera words; the model embeds the prompt itself, adds each
row's ray-map token at its placeholder and passes ``inputs_embeds`` (with ``input_ids``,
so the backbone still finds the image placeholders).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

RAY_TOKEN = "<|ray_map|>"
RAY_CHANNELS = 6


class RayMapToken(nn.Module):
    """Ray maps [M, 6, H, W] (any H, W) -> one token embedding each [M, hidden_size].

    The map is resized to ``map_size`` (it is smooth: a camera has 7 degrees of freedom),
    then two stride-2 3x3 convs, a 4x4 average pool and a zero-initialised linear layer.
    About 0.1M + 512 x hidden parameters (1M for Qwen2.5-VL-3B's 2048).
    """

    def __init__(self, hidden_size: int, channels: tuple[int, int] = (16, 32), map_size: int = 32):
        super().__init__()
        if hidden_size < 1 or map_size < 8:
            raise ValueError(
                f"hidden_size must be >= 1 and map_size >= 8, got {hidden_size}, {map_size}"
            )
        self.map_size = map_size
        c1, c2 = channels
        self.conv = nn.Sequential(
            nn.Conv2d(RAY_CHANNELS, c1, 3, 2, 1),
            nn.GELU(),
            nn.Conv2d(c1, c2, 3, 2, 1),
            nn.GELU(),
            nn.AdaptiveAvgPool2d(4),
        )
        self.out = nn.Linear(c2 * 16, hidden_size)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, rays: torch.Tensor) -> torch.Tensor:
        if rays.ndim != 4 or rays.shape[1] != RAY_CHANNELS:
            raise ValueError(
                f"ray maps must be [M, {RAY_CHANNELS}, H, W] (icwm.envs.raymap), got "
                f"{tuple(rays.shape)}"
            )
        x = rays.to(self.out.weight.dtype)
        if x.shape[-2:] != (self.map_size, self.map_size):
            x = F.interpolate(x, size=(self.map_size, self.map_size), mode="bilinear",
                              align_corners=False)  # fmt: skip
        return self.out(self.conv(x).flatten(1))


def splice_ray_tokens(
    embeds: torch.Tensor, input_ids: torch.Tensor, ray_token_id: int, ray_tokens: torch.Tensor
) -> torch.Tensor:
    """embeds [B, L, D] with ``ray_tokens`` [n, D] added at the n positions where
    ``input_ids`` [B, L] is ``ray_token_id`` (row-major order: the images' order in the
    batch). Returns a new tensor; gradients reach both inputs."""
    where = input_ids == ray_token_id
    n = int(where.sum())
    if n != len(ray_tokens):
        raise ValueError(
            f"{n} ray placeholder tokens in the prompt but {len(ray_tokens)} ray maps: one "
            "map per image that is followed by the placeholder"
        )
    add = torch.zeros_like(embeds)
    add[where] = ray_tokens.to(embeds.dtype)
    return embeds + add
