"""FrozenFeatures: a frozen encoder's features as their own sample keys, computed once per
(dataset, encoder weights) in a named, bounded cache; the dataset's frames stay images."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from icwm.data.dataset import DatasetConfig, DemoDataset, TransformedDataset, collate
from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import camera_rig
from icwm.train.batches import SharedContextPool
from icwm.train.features import (
    FEATURE_KEYS,
    FeatureCache,
    FeaturedDataset,
    FrozenFeatures,
    features_cache_key,
    module_fingerprint,
)
from icwm.types import ClipPool


@pytest.fixture
def tagged_store(tmp_path):
    """2 views x 2 episodes of 8 px frames whose pixel (0, 0) is (view, episode, t)."""
    store = EpisodeStore(tmp_path / "ds", create=True)
    rig = camera_rig((30.0, 60.0))
    for e, length in enumerate((10, 12)):
        rng = np.random.default_rng(e)
        ep = Episode(
            episode_id=f"reach-s{e:05d}", states=rng.normal(size=(length, 4)),
            actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            proprio=rng.normal(size=(length, 8)).astype(np.float32), task="reach",
            instruction="reach", success=True, seed=e,
        )  # fmt: skip
        store.write_episode(ep)
        for v, psi in enumerate(rig):
            img = np.full((length, 8, 8, 3), 7, np.uint8)
            img[:, 0, 0] = np.stack([np.full(length, v), np.full(length, e), np.arange(length)], 1)
            kp = np.zeros((length, 3, 2), np.float32)
            store.write_view(ep.episode_id, psi.to_dict(), psi.key, img, kp)
    return store


class CountingEncoder:
    """frames [L, 8, 8, 3] -> [L, 3]: the (view, episode, t) tag + 0.5; counts frames."""

    def __init__(self):
        self.frames = 0

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        self.frames += len(frames)
        return frames[:, 0, 0, :].astype(np.float32) + 0.5


def _dataset(store, **kw) -> DemoDataset:
    kw = {"n_context": 2, "views": "stored", **kw}
    cfg = DatasetConfig(path=str(store.root), in_memory=True, **kw)
    return DemoDataset(cfg)


def test_features_are_added_under_their_own_keys_and_the_images_stay(tagged_store):
    ds, encode = _dataset(tagged_store), CountingEncoder()
    features = FrozenFeatures.compute(ds, encode, ("ds", "enc"), FeatureCache("t", 2))
    assert encode.frames == 2 * (10 + 12)  # every frame once
    wrapped = TransformedDataset(ds, features)
    for i in (0, 13, len(ds) - 1):
        raw, out = ds[i], wrapped[i]
        assert set(out) == set(raw) | set(FEATURE_KEYS)
        assert torch.equal(raw["query_obs"], out["query_obs"])  # the frames are untouched
        assert raw["query_obs"].dtype == torch.uint8
        tag = raw["query_obs"][:, 0, 0].float() + 0.5
        torch.testing.assert_close(out["query_features"], tag)
        assert out["context_start_features"].shape == (2, 3)
        torch.testing.assert_close(
            out["context_end_features"], raw["context_end"][:, :, 0, 0].float() + 0.5
        )
    again = pickle.loads(pickle.dumps(wrapped))  # what a DataLoader worker receives
    assert torch.equal(again[5]["context_start_features"], wrapped[5]["context_start_features"])
    unknown = {**ds[0], "query_obs": torch.zeros(3, 8, 8, dtype=torch.uint8)}
    with pytest.raises(KeyError, match="query_obs: an image without precomputed features"):
        features(unknown)
    with pytest.raises(ValueError, match="in_memory"):
        FrozenFeatures.compute(
            DemoDataset(DatasetConfig(path=str(tagged_store.root), views="stored")), encode, ("x",)
        )


def test_the_cache_encodes_a_dataset_once_per_encoder_and_stays_bounded(tagged_store):
    cache, encode = FeatureCache("frozen", max_entries=2), CountingEncoder()
    FrozenFeatures.compute(_dataset(tagged_store), encode, ("ds", "a"), cache)
    first = encode.frames
    again = FrozenFeatures.compute(_dataset(tagged_store, n_context=0), encode, ("ds", "a"), cache)
    assert encode.frames == first  # mv after icwm: nothing encoded again
    assert len(again.index) == 2 * (10 + 12)
    FrozenFeatures.compute(_dataset(tagged_store), encode, ("ds", "b"), cache)
    FrozenFeatures.compute(_dataset(tagged_store), encode, ("ds", "c"), cache)
    assert encode.frames == 3 * first and len(cache) == 2
    assert ("ds", "a") not in cache and ("ds", "c") in cache  # the oldest was dropped
    assert "frozen" in repr(cache)


def test_the_cache_key_follows_the_encoder_weights_not_a_file_date():
    a, b = torch.nn.Conv2d(3, 4, 3), torch.nn.Conv2d(3, 4, 3)
    b.load_state_dict(a.state_dict())
    assert module_fingerprint(a) == module_fingerprint(b)
    assert features_cache_key("x", a) == features_cache_key("x", b)
    with torch.no_grad():
        b.weight[0, 0, 0, 0] += 1e-6
    assert module_fingerprint(a) != module_fingerprint(b)


def test_a_shared_context_pool_carries_the_clip_features_along(tagged_store):
    ds = _dataset(tagged_store)
    wrapped = TransformedDataset(ds, FrozenFeatures.compute(ds, CountingEncoder(), ("p",)))
    batch = SharedContextPool(collate, per_view=3)([wrapped[i] for i in range(4)])
    pool, index = batch["context_start"], batch["context_index"]
    feats = batch["context_start_features"]
    assert feats.shape[:2] == pool.shape[:2] == (1, 3)
    torch.testing.assert_close(feats[0], pool[0, :, :, 0, 0].float() + 0.5)
    assert index.shape == (4, 2)


def test_a_repeated_frame_is_one_row_and_a_key_collision_is_refused(tagged_store, monkeypatch):
    import icwm.train.features as features_module

    ds = _dataset(tagged_store)
    plain = FrozenFeatures.compute(ds, CountingEncoder(), ("r",), FeatureCache("t", 1))
    assert len(plain.index) == len(plain.features) == 2 * (10 + 12)  # all frames differ
    monkeypatch.setattr(features_module, "frame_key", lambda chw: 0)  # every frame one key
    with pytest.raises(ValueError, match="two different frames share a key"):
        FrozenFeatures.compute(ds, CountingEncoder(), ("c",), FeatureCache("t", 1))


@pytest.fixture
def probe_store(tagged_store):
    """tagged_store plus a probe pool per view whose clip j ends on clip j+1's start
    frame (as recorded probes do); probe pixel (0, 0) is (100 + view, j, 0)."""
    for v, psi in enumerate(camera_rig((30.0, 60.0))):
        chain = np.full((7, 8, 8, 3), 9, np.uint8)
        chain[:, 0, 0] = np.stack([np.full(7, 100 + v), np.arange(7), np.zeros(7)], 1)
        actions = np.random.default_rng(v).uniform(-1, 1, (6, 5, 7)).astype(np.float32)
        pool = ClipPool(chain[:-1], actions, chain[1:], psi.to_dict())
        tagged_store.write_probes("random", psi.key, {"rgb": pool})
    return tagged_store


@pytest.mark.parametrize(
    "kw",
    [{}, {"context_source": "probes"}, {"context_source": "probes", "false_context": True},
     {"n_context": 0}, {"views": "30", "false_context": True}],
)  # fmt: skip
def test_frame_index_lookup_gives_the_checksum_lookups_features(probe_store, kw):
    """FeaturedDataset (by frame index) and the checksum transform: bit-identical samples."""
    ds = _dataset(probe_store, **{"n_context": 3, **kw})
    features = FrozenFeatures.compute(ds, CountingEncoder(), ("i", str(kw)), FeatureCache("t", 1))
    if kw.get("context_source") == "probes":  # a probe's end is the next one's start: one row
        assert len(features.features) == 2 * (10 + 12) + 2 * 7
    indexed, hashed = FeaturedDataset(ds, features), TransformedDataset(ds, features)
    for epoch in (0, 1):
        indexed.set_epoch(epoch), hashed.set_epoch(epoch)
        for i in range(len(ds)):
            a, b = indexed[i], hashed[i]
            assert a.keys() == b.keys() and a["psi_key"] == b["psi_key"]
            for k in (*FEATURE_KEYS, "query_obs", "context_start", "context_actions"):
                assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), (k, i)


def test_the_training_path_never_hashes_a_frame(probe_store, monkeypatch):
    import icwm.train.features as features_module

    ds = _dataset(probe_store, context_source="probes")
    featured = FeaturedDataset(ds, FrozenFeatures.compute(ds, CountingEncoder(), ("h",)))
    expected = [featured[i] for i in range(5)]

    def no_hashing(chw):
        raise AssertionError("a frame was hashed")

    monkeypatch.setattr(features_module, "frame_key", no_hashing)
    again = pickle.loads(pickle.dumps(featured))  # what a DataLoader worker receives
    for i, want in enumerate(expected):
        assert torch.equal(again[i]["context_end_features"], want["context_end_features"])
    with pytest.raises(AssertionError, match="hashed"):
        featured.transform(ds[0])  # the checksum path (a sample without frame indices)
    missing = FrozenFeatures(featured.transform.index, featured.transform.features, {})
    with pytest.raises(KeyError, match="query_obs: a frame without precomputed features"):
        missing.indexed(*ds.sample_frames(0))


def test_training_steps_on_indexed_features_match_the_checksum_path(probe_store):
    """A few optimiser steps of a frozen-encoder RGB model: the same loss, bit for bit."""
    from icwm.models import build_model
    from icwm.models.config import ModelConfig, SmallBackboneConfig
    from icwm.tokenizers import load_tokenizer
    from support.tiny_real import make_tokenizer

    torch.set_num_threads(1)
    tokenizer = load_tokenizer(make_tokenizer(probe_store.root.parent / "tok"))
    cfg = ModelConfig(
        obs_mode="rgb", image_size=8, n_context=3,
        small=SmallBackboneConfig(conv_channels=(4, 4), spatial_keypoints=2, d_model=16,
                                  n_layer=1, n_head=2, freeze_image_encoder=True),
    )  # fmt: skip
    ds = _dataset(probe_store, n_context=3, context_source="probes")
    torch.manual_seed(0)
    encoder = build_model(cfg, tokenizer).obs_encoder
    features = FrozenFeatures.compute(ds, encoder.frame_features, ("l",), FeatureCache("t", 1))
    losses = {}
    for name, data in (("checksum", TransformedDataset(ds, features)),
                       ("index", FeaturedDataset(ds, features))):  # fmt: skip
        torch.manual_seed(0)
        model = build_model(cfg, tokenizer)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
        losses[name] = []
        for step in range(3):
            loss = model.loss(collate([data[(7 * step + j) % len(data)] for j in range(6)]))
            opt.zero_grad(), loss.backward(), opt.step()
            losses[name].append(loss.item())
    assert losses["index"] == losses["checksum"]
    assert losses["index"][0] != losses["index"][-1]  # it trained


def test_probe_pools_are_encoded_once_per_dataset_and_encoder(probe_store):
    """A second training on the same data and encoder (icwm's seeds in one process)
    encodes neither the views nor the probe pools again, and gets the same features."""
    cache, encode = FeatureCache("t", 2), CountingEncoder()
    ds = _dataset(probe_store, n_context=3, context_source="probes")
    first = FrozenFeatures.compute(ds, encode, ("ds", "a"), cache)
    frames = encode.frames
    assert frames == 2 * (10 + 12) + 2 * (6 + 6)  # the views; each pool's 6 starts and 6 ends
    again = FrozenFeatures.compute(ds, encode, ("ds", "a"), cache)
    assert encode.frames == frames
    assert np.array_equal(first.features, again.features) and first.index == again.index
    FrozenFeatures.compute(ds, encode, ("ds", "b"), cache)  # other encoder weights: anew
    assert encode.frames == 2 * frames
