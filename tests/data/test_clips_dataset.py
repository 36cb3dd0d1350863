"""Clip pools, the per-configuration sampler and the training Dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icwm.data.clips import ClipSampler, ProbeClips, SegmentClips, false_context_key
from icwm.data.dataset import DatasetConfig, DemoDataset, collate
from icwm.data.frames import FrameReader
from icwm.data.store import validate
from icwm.types import SAMPLE_KEYS, ClipPool

VIEW_OF_AZ = {30.0: 0, 60.0: 1, 210.0: 2, 240.0: 3}


def test_segment_clips_are_k_steps_within_one_episode(small_store):
    store, rig = small_store
    reader = FrameReader(store, "rgb", store.episode_ids())
    clips = SegmentClips(rig[1].key, rig[1].to_dict(), reader, store.episode_ids(), clip_steps=4)
    assert len(clips) == (12 - 4) + (9 - 4) + (15 - 4)
    pool = clips.take(np.arange(len(clips)))
    start, end = pool.start_obs[:, 0, 0], pool.end_obs[:, 0, 0]  # (view, episode, t)
    assert (start[:, 0] == 1).all() and (end[:, 0] == 1).all()
    assert (start[:, 1] == end[:, 1]).all()  # same episode
    assert (end[:, 2].astype(int) - start[:, 2] == 4).all()  # o_{t+k}
    # the clip's actions are a_t .. a_{t+k-1} of that episode (gripper slot tags 100e + t)
    tags = pool.actions[:, :, 6]
    expect = 100 * start[:, 1:2].astype(int) + start[:, 2:3] + np.arange(4)
    np.testing.assert_array_equal(tags, expect)


def test_sampler_never_mixes_configurations(small_store):
    store, rig = small_store
    reader = FrameReader(store, "rgb", store.episode_ids())
    sources = {p.key: SegmentClips(p.key, p.to_dict(), reader, store.episode_ids()) for p in rig}
    sampler = ClipSampler(sources)
    rng = np.random.default_rng(0)
    episodes_seen = set()
    for _ in range(60):
        v = int(rng.integers(len(rig)))
        pool = sampler.sample(rig[v].key, 5, rng)
        assert isinstance(pool, ClipPool) and pool.psi == rig[v].to_dict()
        assert (pool.start_obs[:, 0, 0, 0] == v).all() and (pool.end_obs[:, 0, 0, 0] == v).all()
        episodes_seen |= set(pool.start_obs[:, 0, 0, 1].tolist())
    assert episodes_seen == {0, 1, 2}  # from other episodes too
    false = sampler.sample(rig[0].key, 5, rng, false_context=True)  # 30 -> 210
    assert (false.start_obs[:, 0, 0, 0] == 2).all()
    with pytest.raises(KeyError, match="no clip pool for configuration"):
        sampler.sample("az999", 5, rng)


def test_false_context_falls_back_to_nearest_azimuth(small_store):
    _, rig = small_store
    psis = {p.key: p for p in rig[:2] + rig[3:]}  # no 210: 30 + 180 -> nearest is 240
    key, how = false_context_key(rig[0].key, psis)
    assert key == rig[3].key and "nearest is 240" in how
    key, how = false_context_key(rig[1].key, psis)  # 60 + 180 = 240 exists
    assert key == rig[3].key and "psi + 180" in how


def test_probe_pool_round_trip_and_sampling(small_store):
    store, rig = small_store
    obs = np.arange(20 * 3 * 2, dtype=np.float32).reshape(20, 3, 2)
    pool = ClipPool(obs, np.zeros((20, 5, 7), np.float32), obs + 1, rig[0].to_dict())
    store.write_probes("random", rig[0].key, {"keypoints": pool})
    back = store.read_probes("random", rig[0].key, "keypoints")
    with pytest.raises(ValueError, match="not 'rgb'"):
        store.read_probes("random", rig[0].key, "rgb")
    assert validate(store.root)["probe_pools"] == 1
    ds = DemoDataset(
        DatasetConfig(
            path=str(store.root), views="30", obs_mode="keypoints", context_source="probes"
        )
    )
    assert ds[0]["context_start"].shape == (5, 3, 2)
    assert set(ds[0]["context_end"][:, 0, 0].tolist()) <= set((obs + 1)[:, 0, 0].tolist())
    np.testing.assert_array_equal(back.end_obs, obs + 1)
    drawn = ClipSampler({rig[0].key: ProbeClips(back)}).sample(
        rig[0].key, 5, np.random.default_rng(1)
    )
    assert len(set(drawn.start_obs[:, 0, 0].tolist())) == 5  # without replacement


def test_dataset_sample_keys_shapes_and_targets(small_store):
    store, rig = small_store
    ds = DemoDataset(DatasetConfig(path=str(store.root), views="30,60", chunk=5))
    assert len(ds) == 2 * (12 + 9 + 15)
    for i in (0, 11, 40):
        s = ds[i]
        assert set(s) == set(SAMPLE_KEYS)
        v, e, t = s["query_obs"][:, 0, 0].tolist()
        assert s["query_obs"].shape == (3, 8, 8) and s["query_obs"].dtype == torch.uint8
        assert s["context_start"].shape == (5, 3, 8, 8) and s["context_mask"].all()
        assert (s["context_start"][:, 0, 0, 0] == v).all()
        assert s["camera"].tolist() == [(30.0, 60.0)[v], 35.0]
        assert s["psi_key"] == rig[v].key and s["instruction"] == f"reach target {e}"
        # target chunk a_t..a_{t+4}, the episode end padded by repeating the last action
        L = (12, 9, 15)[e]
        want = [100 * e + min(t + j, L - 1) for j in range(5)]
        assert s["actions"][:, 6].tolist() == want
    last = ds[11]  # episode 0, t = 11 = L-1
    assert last["actions"][:, 6].tolist() == [11] * 5
    batch = collate([ds[0], ds[1], ds[2]])
    assert batch["context_actions"].shape == (3, 5, 5, 7) and len(batch["psi_key"]) == 3


def test_dataset_is_deterministic_in_seed_index_epoch(small_store):
    store, _ = small_store
    cfg = DatasetConfig(path=str(store.root), views="stored", seed=3)
    a, b = DemoDataset(cfg), DemoDataset(cfg)
    for i in (0, 7, 100):
        assert torch.equal(a[i]["context_start"], b[i]["context_start"])
    b.set_epoch(1)
    assert any(not torch.equal(a[i]["context_start"], b[i]["context_start"]) for i in range(10))
    c = DemoDataset(DatasetConfig(path=str(store.root), views="stored", seed=4))
    assert any(not torch.equal(a[i]["context_start"], c[i]["context_start"]) for i in range(10))
    loader = torch.utils.data.DataLoader(a, batch_size=4, num_workers=1, collate_fn=collate)
    first = next(iter(loader))
    assert torch.equal(first["context_start"][2], a[2]["context_start"])


def test_dataset_variants(small_store):
    store, rig = small_store
    root = str(store.root)
    mv = DemoDataset(DatasetConfig(path=root, n_context=0))  # "train" split: 30, 60, 240
    assert mv.view_keys == sorted([rig[0].key, rig[1].key, rig[3].key])
    s = mv[0]
    assert s["context_start"].shape == (0, 3, 8, 8) and s["context_actions"].shape == (0, 5, 7)
    single = DemoDataset(DatasetConfig(path=root, single_view=60.0))
    assert single.view_keys == [rig[1].key]
    kp = DemoDataset(DatasetConfig(path=root, views="210", obs_mode="keypoints", in_memory=True))
    s = kp[3]
    assert s["query_obs"].shape == (3, 2) and s["query_obs"][0, 0] == 2
    assert (s["context_end"][:, 0, 0] == 2).all()
    false = DemoDataset(DatasetConfig(path=root, views="30", false_context=True))
    assert (false[0]["context_start"][:, 0, 0, 0] == 2).all()  # clips from 210
    assert false[0]["camera"][0] == 30.0  # the sample's own psi is unchanged


def test_dataset_bad_config_names_choices(small_store):
    store, _ = small_store
    with pytest.raises(ValueError, match="stored azimuths"):
        DemoDataset(DatasetConfig(path=str(store.root), views="45"))
    with pytest.raises(ValueError, match="not a stored psi key"):
        DemoDataset(DatasetConfig(path=str(store.root), views=("front",)))
    with pytest.raises(ValueError, match="have: none"):
        DemoDataset(DatasetConfig(path=str(store.root), context_source="probes"))
    with pytest.raises(ValueError, match="not in the dataset"):
        DemoDataset(DatasetConfig(path=str(store.root), tasks=("stack",)))


def test_frame_reader_fast_path_matches_zarr_and_names_bad_chunks(small_store):
    from icwm.data.frames import FrameFile
    from icwm.data.store import DatasetError

    store, rig = small_store
    eid, key = "reach-s00002", rig[3].key
    reader = FrameReader(store, "rgb", store.episode_ids())
    assert isinstance(reader._array(eid, key), FrameFile)
    ref = store.view_array(eid, key, "rgb")[...]
    for t in (0, 7, 14):
        np.testing.assert_array_equal(reader.frame(eid, key, t), ref[t])
    chunks = store.view_dir(eid, key) / "images" / "c"
    (chunks / "5" / "0" / "0" / "0").unlink()
    with pytest.raises(DatasetError, match="frame 5 is missing"):
        reader.frame(eid, key, 5)
    raw = bytearray((chunks / "6" / "0" / "0" / "0").read_bytes())
    raw[-6] ^= 0xFF
    (chunks / "6" / "0" / "0" / "0").write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="frame 6 chunk is corrupted"):
        reader.frame(eid, key, 6)


def test_frame_reader_reads_keypoints_of_one_frame_episodes(store_factory, tmp_path):
    # A 1-frame keypoints array has frame-sized chunks too; the reader once looked for it
    # under images/ and reported the frame missing.
    store, rig = store_factory(tmp_path / "one", lengths=(1, 4))
    reader = FrameReader(store, "keypoints", store.episode_ids())
    for eid in store.episode_ids():
        for v, psi in enumerate(rig):
            ref = store.view_array(eid, psi.key, "keypoints")[...]
            assert reader.frame(eid, psi.key, 0)[0, 0] == v
            np.testing.assert_array_equal(reader.frame(eid, psi.key, 0), ref[0])
