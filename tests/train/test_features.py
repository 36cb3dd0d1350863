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
    FrozenFeatures,
    features_cache_key,
    module_fingerprint,
)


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
    kw = {"n_context": 2, **kw}
    cfg = DatasetConfig(path=str(store.root), views="stored", in_memory=True, **kw)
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
