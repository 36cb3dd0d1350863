"""The small model on the synthetic reach task that the model tests share: ``ENV`` (3 clips,
chunks of 2), ``TOKENIZER``, ``TINY`` (a 2-layer, d_model 32 icwm) and ``tiny_model``."""

from __future__ import annotations

import dataclasses

import torch

from icwm.models import ModelConfig, build_model
from icwm.models.config import SmallBackboneConfig
from icwm.train.synthetic import SyntheticReach, UniformTokenizer

ENV = SyntheticReach(n_context=3, chunk=2)
TOKENIZER = UniformTokenizer(chunk=2)
TINY = ModelConfig(
    variant="icwm",
    n_keypoints=ENV.n_keypoints,
    n_context=3,
    chunk=2,
    max_action_tokens=16,
    small=SmallBackboneConfig(
        d_model=32, n_layer=2, n_head=2, keypoint_hidden=32, max_instruction_words=10
    ),
)


def tiny_model(variant: str, seed: int = 0, **small):
    """``TINY`` as ``variant`` with these small-backbone fields, seeded, in eval mode."""
    torch.manual_seed(seed)
    cfg = dataclasses.replace(TINY, variant=variant).with_small(**small)
    return build_model(cfg, TOKENIZER).eval()


def ray_batch(n: int = 4, seed: int = 0, azimuths=(30.0, 120.0)) -> dict:
    """``ENV.batch`` plus what ``RayMapCollate`` adds: each row's true ``ray_map`` [B, 6, 32,
    32] and ``camera_params`` [B, 4] (azimuth, elevation, distance, fovy)."""
    import numpy as np

    from icwm.envs.raymap import ray_map

    b = ENV.batch(n, azimuths, np.random.default_rng(seed))
    cams = [ENV.camera(az) for az, _ in b["camera"]]
    b["ray_map"] = torch.from_numpy(np.stack([ray_map(c, 32) for c in cams]))
    b["camera_params"] = torch.tensor(
        [[np.radians(c.azimuth_deg), np.radians(c.elevation_deg), c.distance,
          np.radians(c.fovy_deg)] for c in cams], dtype=torch.float32,
    )  # fmt: skip
    return b
