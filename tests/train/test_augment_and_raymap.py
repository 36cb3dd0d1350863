"""Random-crop augmentation and the exp_ray ray-map collate, unit level and through
run_training on the real data layer."""

import dataclasses

import numpy as np
import pytest
import torch

from icwm.data.dataset import DatasetConfig, DemoDataset, collate
from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import camera_rig
from icwm.envs.raymap import ray_map
from icwm.models.config import ModelConfig, SmallBackboneConfig
from icwm.train.augment import random_shift, step_generator
from icwm.train.batches import RayMapCollate
from icwm.train.checkpoint import load_model
from icwm.train.commands import run_training
from icwm.train.config import TrainConfig
from support.tiny_real import AZIMUTHS, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


def _dot_images(lead: tuple[int, ...], size: int = 16) -> torch.Tensor:
    """uint8 [*lead, 3, size, size], black with one white pixel at the centre."""
    x = torch.zeros((*lead, 3, size, size), dtype=torch.uint8)
    x[..., size // 2, size // 2] = 255
    return x


def _dot(img: torch.Tensor) -> tuple[int, int]:
    rows, cols = torch.nonzero(img[0] == 255, as_tuple=True)
    assert len(rows) == 1
    return int(rows[0]), int(cols[0])


def test_random_shift_moves_images_and_their_rays_together():
    b, n, pad, size = 6, 3, 3, 16
    rays = torch.arange(b * 6 * size * size, dtype=torch.float32).view(b, 6, size, size)
    batch = {
        "query_obs": _dot_images((b,)),
        "ray_map": rays,
        "context_start": _dot_images((b, n)),
        "context_end": _dot_images((b, n)),
        "context_actions": torch.zeros(b, n, 5, 7),
    }
    out = random_shift(batch, pad, step_generator(0, 5))
    again = random_shift(batch, pad, step_generator(0, 5))
    assert all(torch.equal(out[k], again[k]) for k in out)  # a function of (seed, step)
    assert out["query_obs"].shape == batch["query_obs"].shape
    moved = 0
    for i in range(b):
        r, c = _dot(out["query_obs"][i])
        dy, dx = size // 2 - r, size // 2 - c  # out[y, x] = in[y + dy, x + dx]
        assert max(abs(dy), abs(dx)) <= pad
        moved += (dy, dx) != (0, 0)
        # the ray map moved by the same offset: the dot's pixel keeps the centre's ray
        assert torch.equal(out["ray_map"][i, :, r, c], rays[i, :, size // 2, size // 2])
        for j in range(n):  # a clip's start and end move together
            assert _dot(out["context_start"][i, j]) == _dot(out["context_end"][i, j])
    assert moved >= b // 2
    assert torch.equal(out["context_actions"], batch["context_actions"])
    # keypoints / precomputed features are not images: left alone
    kp = {"query_obs": torch.rand(4, 3, 2)}
    assert torch.equal(random_shift(kp, pad, step_generator(0, 0))["query_obs"], kp["query_obs"])
    with pytest.raises(ValueError, match="share H x W"):
        random_shift({**batch, "ray_map": rays[..., :8, :8]}, pad, step_generator(0, 0))


def test_random_crop_config_is_checked(tmp_path):
    with pytest.raises(ValueError, match="rgb"):
        tiny_config(tmp_path, random_crop=2)
    cfg = tiny_config(tmp_path)
    rgb = dataclasses.replace(cfg.model, obs_mode="rgb", image_size=16)
    with pytest.raises(ValueError, match="random_crop"):
        dataclasses.replace(cfg, model=rgb, random_crop=16)


def test_ray_map_collate_reads_each_rows_camera(tmp_path):
    cfg = tiny_config(tmp_path, "exp_ray").aligned()
    ds = DemoDataset(cfg.data)
    samples = [ds[i] for i in range(0, len(ds), max(1, len(ds) // 5))]
    batch = RayMapCollate(collate, ds.psis, 12)(samples)
    assert batch["ray_map"].shape == (len(samples), 6, 12, 12)
    for row, key in zip(batch["ray_map"], batch["psi_key"], strict=True):
        np.testing.assert_array_equal(row.numpy(), ray_map(ds.psis[key].camera, 12))
    assert len(set(batch["psi_key"])) == 2
    with pytest.raises(KeyError, match="no psi"):
        RayMapCollate(collate, {}, 12)(samples)


def test_exp_ray_trains_and_generates(tmp_path):
    run_dir = run_training(tiny_config(tmp_path, "exp_ray"))
    model, tokenizer, cfg = load_model(run_dir)
    assert cfg.model.variant == "exp_ray" and cfg.data.n_context == 0
    ds = DemoDataset(cfg.data)
    batch = RayMapCollate(collate, ds.psis, cfg.model.image_size)([ds[0], ds[1]])
    ids = model.generate(batch, max_new_tokens=8)
    assert len(ids) == 2 and all(0 <= i < tokenizer.vocab_size for row in ids for i in row)


def _rgb_dataset(root, size=16, episodes=2, length=10):
    """make_dataset's episodes with random RGB views (a view is written once)."""
    store = EpisodeStore(root, create=True)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        ep = Episode(
            episode_id=f"reach-s{e:05d}", states=rng.normal(size=(length, 4)),
            actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            proprio=rng.normal(size=(length, 8)).astype(np.float32), task="reach",
            instruction="reach the red target", success=True, seed=e,
        )  # fmt: skip
        store.write_episode(ep)
        for psi in camera_rig(AZIMUTHS):
            imgs = rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8)
            store.write_view(ep.episode_id, psi.to_dict(), psi.key, images=imgs)
    return root


def test_rgb_training_with_random_crop(tmp_path, variant="exp_ray"):
    """Shifted images and ray maps through the real loop (the ray map must follow)."""
    base = tiny_config(tmp_path, variant)
    data = _rgb_dataset(tmp_path / "rgb")
    model = ModelConfig(
        variant=variant,
        obs_mode="rgb",
        image_size=16,
        n_context=0,
        small=SmallBackboneConfig(
            conv_channels=(4, 4),
            spatial_keypoints=2,
            d_model=32,
            n_layer=1,
            n_head=2,
            keypoint_hidden=16,
        ),
    )
    cfg = TrainConfig(
        model=model,
        data=DatasetConfig(path=str(data), views="stored", obs_mode="rgb", in_memory=True),
        tokenizer=base.tokenizer, out=str(tmp_path / f"run-{variant}"), steps=3,
        batch_size=4, warmup_steps=1, log_every=1, ckpt_every=3, random_crop=2,
    )  # fmt: skip
    model, _, saved = load_model(run_training(cfg))
    assert saved.random_crop == 2 and saved.model.variant == variant
