"""EXP-ray: MV plus the true camera's Plücker ray map, read at the image keypoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from icwm.envs.camera import project
from icwm.envs.psi import CameraConfig
from icwm.envs.raymap import ray_map, ray_point_distance
from icwm.models import ModelConfig, build_model
from icwm.models.config import SmallBackboneConfig
from icwm.models.encoders import read_rays
from icwm.train.synthetic import SyntheticReach, UniformTokenizer

ENV = SyntheticReach(n_context=0, chunk=2)
TOKENIZER = UniformTokenizer(chunk=2)
KEYPOINTS = ModelConfig(
    variant="exp_ray",
    n_keypoints=ENV.n_keypoints,
    n_context=0,
    chunk=2,
    max_action_tokens=16,
    small=SmallBackboneConfig(
        d_model=32, n_layer=1, n_head=2, keypoint_hidden=32, max_instruction_words=10
    ),
)
RGB = ModelConfig(
    variant="exp_ray",
    obs_mode="rgb",
    image_size=32,
    n_context=0,
    chunk=2,
    max_action_tokens=16,
    small=SmallBackboneConfig(
        conv_channels=(8, 8),
        spatial_keypoints=4,
        d_model=32,
        n_layer=1,
        n_head=2,
        keypoint_hidden=32,
        max_instruction_words=10,
    ),
)


pytestmark = pytest.mark.usefixtures("one_thread")


def make(cfg: ModelConfig, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(cfg, TOKENIZER).eval()


def keypoint_batch(n: int = 4, size: int = 32, seed: int = 0) -> dict:
    b = ENV.batch(n, (30.0, 120.0), np.random.default_rng(seed))
    b["ray_map"] = np.stack([ray_map(ENV.camera(az), size) for az, _ in b["camera"]])
    return b


def rgb_batch(n: int = 3, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    cams = [CameraConfig(azimuth_deg=a) for a in (30.0, 135.0, 300.0)[:n]]
    return {
        "query_obs": torch.from_numpy(rng.integers(0, 256, (n, 3, 32, 32), dtype=np.uint8)),
        "instruction": ["reach the red block"] * n,
        "camera": torch.tensor([[c.azimuth_deg, c.elevation_deg] for c in cams]),
        "ray_map": torch.from_numpy(np.stack([ray_map(c, 32) for c in cams])),
        "actions": rng.uniform(-1, 1, (n, 2, 7)).astype(np.float32),
    }


@pytest.mark.parametrize("cfg", [KEYPOINTS, RGB, KEYPOINTS.with_small(keypoint_tokens=True)])
def test_parameters_are_mvs_plus_the_wider_first_layer(cfg):
    mv = make(dataclasses.replace(cfg, variant="mv"))
    ray = make(cfg)
    n_mv, n_ray = (sum(p.numel() for p in m.parameters()) for m in (mv, ray))
    points = cfg.small.spatial_keypoints if cfg.obs_mode == "rgb" else cfg.n_keypoints
    extra = 6 * cfg.small.keypoint_hidden * (1 if cfg.small.keypoint_tokens else points)
    assert n_ray - n_mv == extra


@pytest.mark.parametrize("cfg,make_batch", [(KEYPOINTS, keypoint_batch), (RGB, rgb_batch)])
def test_psi_enters_only_through_the_map(cfg, make_batch):
    model, b = make(cfg), make_batch()
    assert model.instruction_texts(b) == list(b["instruction"])  # no camera words
    with torch.no_grad():
        logits, _ = model(b)
        # The camera angle input (EXP's) is ignored ...
        other = {**b, "camera": torch.as_tensor(b["camera"]) + 90.0}
        assert torch.equal(model(other)[0], logits)
        # ... the ray map is read: another camera's map changes the output.
        rays = torch.as_tensor(b["ray_map"])
        moved = {**b, "ray_map": torch.roll(rays, 1, dims=0)}
        assert not torch.allclose(model(moved)[0], logits, atol=1e-5)
    with pytest.raises(ValueError, match="ray_map"):
        model({k: v for k, v in b.items() if k != "ray_map"})
    with pytest.raises(ValueError, match="ray_map has shape"):
        model({**b, "ray_map": rays[:, :3]})


def test_frozen_features_and_images_give_the_same_tokens():
    cfg = RGB.with_small(freeze_image_encoder=True)
    model, b = make(cfg), rgb_batch()
    feats = model.obs_encoder.frame_features(b["query_obs"].permute(0, 2, 3, 1).numpy())
    with torch.no_grad():
        from_images = model(b)[0]
        from_features = model({**b, "query_features": torch.from_numpy(feats)})[0]
    torch.testing.assert_close(from_images, from_features)
    with pytest.raises(ValueError, match="need a frozen image encoder"):
        make(RGB)({**b, "query_features": torch.from_numpy(feats)})


def test_keypoints_read_the_ray_through_their_point():
    """A given keypoint (icwm.envs.camera.project) reads the ray through its world point."""
    rng = np.random.default_rng(1)
    for cam in (CameraConfig(azimuth_deg=45.0), CameraConfig(azimuth_deg=200.0, fovy_deg=60.0)):
        points = rng.uniform(-0.15, 0.15, size=(6, 3))
        uv = torch.from_numpy(project(cam, points)).float()[None]  # [1, 6, 2]
        size = 64
        rays = torch.from_numpy(ray_map(cam, size).copy())[None]
        read = read_rays(rays, uv, align_corners=False)[0].numpy()  # [6, 6]
        depth = np.linalg.norm(points - np.asarray(cam.position()), axis=1)
        pixel = depth * 2 * np.tan(np.radians(cam.fovy_deg) / 2) / size
        # bilinear between unit rays: renormalise d, m scales with it
        norm = np.linalg.norm(read[:, :3], axis=1, keepdims=True)
        assert (ray_point_distance(read / norm, points) < 0.5 * pixel).all()


def test_generate_runs_and_other_variants_ignore_the_map():
    model, b = make(KEYPOINTS), keypoint_batch()
    ids = model.generate(b, max_new_tokens=4)
    assert len(ids) == 4 and all(0 <= i < TOKENIZER.vocab_size for row in ids for i in row)
    mv = make(dataclasses.replace(KEYPOINTS, variant="mv"))
    with torch.no_grad():
        a = mv(b)[0]
        c = mv({**b, "ray_map": torch.zeros_like(torch.as_tensor(b["ray_map"]))})[0]
    assert torch.equal(a, c)
