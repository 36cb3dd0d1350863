"""Training-time image augmentation: random shifts (pad + random crop, as in DrQ).

``random_shift`` moves every image of a batch by a random offset of up to ``pad`` pixels
in each axis, filling the border by repeating the edge pixels (the same as padding with
``replicate`` and cropping back to H x W). A context clip's start and end frames get the
same offset (the image motion between them is the clip's signal), and an exp_ray query's
ray map moves with its image, so each pixel keeps its own ray (the repeated border pixels
repeat the border rays; the rays there are off by at most ``pad`` pixels).

Images must be encoded after the shift, so with a frozen encoder the features cannot be
computed once: ``icwm.train.commands`` then encodes frames on the fly (measured cost in
docs/exp_ray.md). The offsets come from a generator seeded by (seed, step, rank), so an
exactly resumed run sees the same shifts.
"""

from __future__ import annotations

from typing import Any

import torch


def _shift(x: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """x [M, C, H, W] moved by per-image offsets dy, dx [M] (edge pixels repeated)."""
    m, _, h, w = x.shape
    rows = (torch.arange(h, device=x.device)[None] + dy[:, None]).clamp(0, h - 1)  # [M, H]
    cols = (torch.arange(w, device=x.device)[None] + dx[:, None]).clamp(0, w - 1)  # [M, W]
    idx = torch.arange(m, device=x.device)[:, None, None]
    return x[idx, :, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2).contiguous()


def _offsets(m: int, pad: int, generator: torch.Generator, device) -> torch.Tensor:
    return torch.randint(-pad, pad + 1, (2, m), generator=generator).to(device)


def _is_image(x: Any) -> bool:
    return isinstance(x, torch.Tensor) and x.dtype == torch.uint8 and x.ndim >= 4


def random_shift(batch: dict[str, Any], pad: int, generator: torch.Generator) -> dict[str, Any]:
    """A copy of ``batch`` with query_obs [B, 3, H, W] (and ray_map [B, 6, H, W] by the
    same offsets) and context_start / context_end [B, N, 3, H, W] (the same offset for a
    clip's two frames) shifted by up to ``pad`` pixels. Non-image observations (keypoints,
    precomputed features) are left unchanged."""
    if pad < 0:
        raise ValueError(f"random-shift pad must be >= 0, got {pad}")
    out = dict(batch)
    if pad == 0:
        return out
    query = batch.get("query_obs")
    if _is_image(query):
        dy, dx = _offsets(len(query), pad, generator, query.device)
        out["query_obs"] = _shift(query, dy, dx)
        rays = batch.get("ray_map")
        if rays is not None:
            if rays.shape[-2:] != query.shape[-2:]:
                raise ValueError(
                    f"random shift moves the ray map with its image: ray_map {tuple(rays.shape)}"
                    f" and query_obs {tuple(query.shape)} must share H x W"
                )
            out["ray_map"] = _shift(rays, dy, dx)
    start, end = batch.get("context_start"), batch.get("context_end")
    if _is_image(start) and start.ndim == 5 and start.shape[1] > 0:
        lead = start.shape[:2]
        dy, dx = _offsets(lead.numel(), pad, generator, start.device)
        for name, x in (("context_start", start), ("context_end", end)):
            out[name] = _shift(x.flatten(0, 1), dy, dx).view(x.shape)
    return out


def step_generator(seed: int, step: int, rank: int = 0) -> torch.Generator:
    """The generator of one step's shifts (a function of seed, step and process only)."""
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 257 + rank)
