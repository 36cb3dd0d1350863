"""Storage format: round trip, atomic writes, validate naming the first problem."""

from __future__ import annotations

import json

import numpy as np
import pytest

from icwm.data.store import (
    DatasetError,
    Episode,
    EpisodeStore,
    atomic_dir,
    info,
    read_action_sequences,
    remove_stale_tmp,
    validate,
)


def test_round_trip_and_info(small_store):
    store, rig = small_store
    ids = store.episode_ids()
    assert ids == ["reach-s00000", "reach-s00001", "reach-s00002"]
    ep = store.read_episode("reach-s00001")
    assert ep.actions.shape == (9, 7) and ep.states.dtype == np.float64
    assert ep.actions[3, 6] == 103 and ep.instruction == "reach target 1"
    imgs = store.view_array("reach-s00001", rig[2].key, "rgb")
    assert imgs.shape == (9, 8, 8, 3) and imgs[4][0, 0].tolist() == [2, 1, 4]
    seqs = read_action_sequences(store.root)
    assert [len(s) for s in seqs] == [12, 9, 15]
    summary = info(store.root)
    assert summary["episodes"] == 3 and summary["steps"] == 36
    assert summary["views"] == {p.key: 3 for p in rig} and summary["size_bytes"] > 0
    assert validate(store.root)["views"] == 4


def test_not_a_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="not an icwm dataset"):
        EpisodeStore(tmp_path)


def test_failed_write_leaves_nothing_visible(tmp_path):
    store = EpisodeStore(tmp_path / "ds", create=True)
    bad = Episode("e0", np.zeros((3, 2)), np.zeros((4, 7)), np.zeros((3, 8)), "t", "i", True, 0)
    with pytest.raises(ValueError, match="share L"):
        store.write_episode(bad)
    with pytest.raises(RuntimeError), atomic_dir(store.episode_dir("e1")) as tmp:
        (tmp / "half").write_text("x")
        raise RuntimeError("killed mid-write")
    assert store.episode_ids() == []
    assert not list((tmp_path / "ds" / "episodes").iterdir())


def test_stale_tmp_of_dead_writer_is_removed(tmp_path):
    store = EpisodeStore(tmp_path / "ds", create=True)
    (store.root / "episodes" / ".tmp-e0.999999999.abcd").mkdir()  # pid that cannot exist
    assert store.episode_ids() == []
    assert remove_stale_tmp(store.root) == 1


def _first_view_dir(store, rig):
    return store.view_dir("reach-s00001", rig[1].key)


def test_validate_names_missing_view(small_store):
    store, rig = small_store
    import shutil

    shutil.rmtree(_first_view_dir(store, rig))
    with pytest.raises(DatasetError, match=f"reach-s00001: missing view {rig[1].key}"):
        validate(store.root)


def test_validate_names_corrupted_chunk(small_store):
    store, rig = small_store
    chunk = _first_view_dir(store, rig) / "images" / "c" / "4" / "0" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="reach-s00001 view .* images: chunk file") as e:
        validate(store.root)
    assert str(chunk) in str(e.value) and "corrupted" in str(e.value)


@pytest.mark.parametrize(
    ("target", "content", "match"),
    [
        ("icwm_dataset.json", "[]", r"icwm_dataset.json must hold a JSON object, not list"),
        ("icwm_dataset.json", "{not json", r"icwm_dataset.json is not valid JSON"),
        ("episodes/reach-s00001/meta.json", "length", r"meta.json: field 'length' must be int"),
        ("episodes/reach-s00001/meta.json", "success", r"meta.json: field 'success' must be bool"),
        ("episodes/reach-s00001/meta.json", "[1]", r"meta.json must hold a JSON object"),
        ("episodes/reach-s00001/actions/zarr.json", "{bad", r"actions/zarr.json is damaged"),
        ("episodes/reach-s00001/actions/zarr.json", "{}", r"actions/zarr.json is damaged"),
    ],
)
def test_damaged_metadata_names_the_file_and_field(small_store, target, content, match):
    store, _ = small_store
    path = store.root / target
    if content in ("length", "success"):  # one field of a valid file gets a wrong type
        meta = json.loads(path.read_text())
        meta[content] = "abc"
        content = json.dumps(meta)
    path.write_text(content)
    with pytest.raises(DatasetError, match=match) as e:
        validate(store.root)
    assert str(path.parent) in str(e.value)
    if "meta.json" in target or target == "icwm_dataset.json":
        with pytest.raises(DatasetError, match=match):
            info(store.root)


def test_validate_names_truncated_chunk(small_store):
    store, rig = small_store
    chunk = _first_view_dir(store, rig) / "images" / "c" / "2" / "0" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:5])
    with pytest.raises(DatasetError, match="corrupted or truncated"):
        validate(store.root)


def test_validate_names_missing_chunk_file(small_store):
    store, rig = small_store
    (store.episode_dir("reach-s00002") / "actions" / "c" / "0" / "0").unlink()
    with pytest.raises(DatasetError, match="reach-s00002 actions: chunk 0/0 is missing"):
        validate(store.root)


def test_validate_names_wrong_shape(tmp_path, store_factory):
    store, rig = store_factory(tmp_path / "ds", lengths=(6,))
    meta_path = store.episode_dir("reach-s00000") / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["length"] = 7
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="states: length 6 but meta.json says 7"):
        validate(store.root)


def test_write_view_rejects_wrong_shape(small_store):
    store, rig = small_store
    with pytest.raises(ValueError, match=r"images must be uint8 \[12, H, W, 3\]"):
        store.write_view("reach-s00000", rig[0].to_dict(), "x", np.zeros((11, 8, 8, 3), np.uint8))
