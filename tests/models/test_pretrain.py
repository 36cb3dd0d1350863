"""Encoder pretraining on rendered keypoints: runs, saves atomically, loads into a model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import camera_rig
from icwm.models import ModelConfig, build_model
from icwm.models.config import SmallBackboneConfig
from icwm.train.pretrain import EncoderPretrainConfig, load_encoder_init, pretrain_encoder
from icwm.train.synthetic import UniformTokenizer


def make_store(root, azimuths=(30.0, 60.0), lengths=(4, 3), keypoints=True):
    """8 px frames whose keypoint is the bright pixel's position."""
    store = EpisodeStore(root, create=True)
    rng = np.random.default_rng(0)
    for e, length in enumerate(lengths):
        ep = Episode(
            episode_id=f"reach-s{e:05d}", states=np.zeros((length, 4)),
            actions=np.zeros((length, 7), np.float32), proprio=np.zeros((length, 8), np.float32),
            task="reach", instruction="reach", success=True, seed=e,
        )  # fmt: skip
        store.write_episode(ep)
        for psi in camera_rig(azimuths):
            img = np.zeros((length, 8, 8, 3), np.uint8)
            pix = rng.integers(0, 8, (length, 2))
            img[np.arange(length), pix[:, 1], pix[:, 0]] = 255
            kp = (pix[:, None, :] / 3.5 - 1.0).astype(np.float32)
            store.write_view(ep.episode_id, psi.to_dict(), psi.key, img, kp if keypoints else None)
    return store, None


def test_pretrained_encoder_is_saved_and_loads_into_a_matching_model(tmp_path):
    store, _ = make_store(tmp_path / "ds")
    cfg = EncoderPretrainConfig(
        dataset=str(store.root), out=str(tmp_path / "enc"), views="stored", image_size=8,
        conv_channels=(4, 4), spatial_keypoints=4, steps=3, batch_size=4,
    )  # fmt: skip
    out = pretrain_encoder(cfg)
    assert (out / "encoder.safetensors").is_file() and (out / "encoder.json").is_file()
    model_cfg = ModelConfig(
        variant="exp",
        obs_mode="rgb",
        image_size=8,
        chunk=2,
        small=SmallBackboneConfig(
            conv_channels=(4, 4), spatial_keypoints=4, d_model=16, n_layer=1, n_head=2
        ),
    )
    model = build_model(model_cfg, UniformTokenizer(chunk=2))
    before = {k: v.clone() for k, v in model.obs_encoder.backbone.state_dict().items()}
    load_encoder_init(model, out)
    from safetensors.torch import load_file

    saved = load_file(str(out / "encoder.safetensors"))
    after = model.obs_encoder.backbone.state_dict()
    assert all(torch.equal(after[k], saved[k]) for k in saved)
    assert any(not torch.equal(after[k], before[k]) for k in saved)
    other = build_model(
        ModelConfig(**{**model_cfg.__dict__, "conv_channels": (4, 8)}), UniformTokenizer(chunk=2)
    )
    with pytest.raises(ValueError, match="pretrained with"):
        load_encoder_init(other, out)


def test_views_without_keypoints_are_refused(tmp_path):
    from icwm.data.store import DatasetError

    store, _ = make_store(tmp_path / "ds", azimuths=(90.0,), keypoints=False)
    cfg = EncoderPretrainConfig(dataset=str(store.root), out=str(tmp_path / "e"), views="90",
                                image_size=8, steps=1)  # fmt: skip
    with pytest.raises(DatasetError, match="needs both"):
        pretrain_encoder(cfg)


def test_frozen_encoder_takes_its_features_in_place_of_images_and_gets_no_gradient(tmp_path):
    """freeze_image_encoder: the conv stem gets no gradient, and feeding frame_features'
    output gives exactly the loss that feeding the images does (what training relies on)."""
    tok = UniformTokenizer(chunk=2)
    cfg = ModelConfig(
        variant="icwm",
        obs_mode="rgb",
        image_size=8,
        chunk=2,
        n_context=2,
        small=SmallBackboneConfig(
            conv_channels=(4, 4),
            spatial_keypoints=4,
            d_model=16,
            n_layer=1,
            n_head=2,
            freeze_image_encoder=True,
        ),
    )
    torch.manual_seed(0)
    model = build_model(cfg, tok)
    rng = np.random.default_rng(0)
    query = rng.integers(0, 255, (3, 8, 8, 3), dtype=np.uint8)
    start = rng.integers(0, 255, (3, 2, 8, 8, 3), dtype=np.uint8)
    end = rng.integers(0, 255, (3, 2, 8, 8, 3), dtype=np.uint8)
    chw = lambda x: torch.from_numpy(np.moveaxis(x, -1, -3).copy())  # noqa: E731
    common = {
        "context_actions": torch.zeros(3, 2, cfg.clip_steps, 7), "instruction": ["reach"] * 3,
        "camera": torch.zeros(3, 2), "actions": torch.zeros(3, 2, 7),
    }  # fmt: skip
    images = {**common, "query_obs": chw(query), "context_start": chw(start),
              "context_end": chw(end)}  # fmt: skip
    feats = model.obs_encoder.frame_features
    clip_feats = lambda x: torch.from_numpy(feats(x.reshape(6, 8, 8, 3)).reshape(3, 2, -1))  # noqa: E731
    features = {
        **images, "query_features": torch.from_numpy(feats(query)),
        "context_start_features": clip_feats(start), "context_end_features": clip_feats(end),
    }  # fmt: skip
    loss_images, loss_features = model.loss(images), model.loss(features)
    torch.testing.assert_close(loss_images, loss_features)
    # the features keys are what is read: other features give another loss
    other = {**features, "query_features": features["query_features"] + 0.5}
    assert not torch.allclose(model.loss(other), loss_features)
    # no guessing from the tensor: features where images belong are refused
    with pytest.raises(ValueError, match="query_obs has shape"):
        model.loss({**images, "query_obs": features["query_features"]})
    loss_images.backward()
    assert all(p.grad is None for p in model.obs_encoder.backbone.parameters())
    assert model.obs_encoder.to_tokens[0].weight.grad is not None  # the rest trains
    with pytest.raises(ValueError, match="obs_mode='rgb' only"):
        ModelConfig(obs_mode="keypoints", small=SmallBackboneConfig(freeze_image_encoder=True))


@pytest.mark.parametrize("lengths", [(4,), (4, 3, 5)])
def test_pretraining_runs_on_datasets_of_under_ten_episodes(tmp_path, lengths):
    """Every 10th episode is held out; with one episode (a libero-tiny demo) that left no
    training frame and torch.randint crashed on the empty range."""
    store, _ = make_store(tmp_path / "ds", lengths=lengths)
    cfg = EncoderPretrainConfig(
        dataset=str(store.root), out=str(tmp_path / "enc"), views="stored", image_size=8,
        conv_channels=(4, 4), spatial_keypoints=4, steps=2, batch_size=4,
    )  # fmt: skip
    assert (pretrain_encoder(cfg) / "encoder.safetensors").is_file()
