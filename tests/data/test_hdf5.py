"""The robomimic/LIBERO HDF5 reader on a small file written in that layout."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from icwm.data.hdf5 import import_hdf5, iter_hdf5_episodes, read_hdf5_meta
from icwm.data.store import EpisodeStore, validate


def write_libero_file(path, lengths=(6, 4, 5), fail=(), with_obs=True):
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {
                "env_name": "Libero_Tabletop_Manipulation",
                "type": 1,
                "env_kwargs": {"camera_heights": 128},
            }
        )
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_tabletop_manipulation",
                "language_instruction": "put the bowl on the plate",
            }
        )
        data.attrs["total"] = sum(lengths)
        for k, L in enumerate(lengths):
            demo = data.create_group(f"demo_{k}")
            demo.attrs["num_samples"] = L
            demo.create_dataset("states", data=rng.normal(size=(L, 11)))
            actions = rng.uniform(-1, 1, (L, 7)).astype(np.float32)
            actions[1, :6] = 0.0  # a no-op step (gripper unchanged)
            actions[1, 6] = actions[0, 6]
            demo.create_dataset("actions", data=actions)
            dones = np.zeros(L, np.uint8)
            dones[-1] = k not in fail
            demo.create_dataset("dones", data=dones)
            if with_obs:
                obs = demo.create_group("obs")
                obs.create_dataset("ee_pos", data=np.full((L, 3), k, np.float64))
                obs.create_dataset("ee_ori", data=np.ones((L, 3)))
                obs.create_dataset("gripper_states", data=np.full((L, 2), 0.5))
                obs.create_dataset("agentview_rgb", data=np.zeros((L, 4, 4, 3), np.uint8))
        data.create_group("demo_10")  # numeric order: demo_10 after demo_2 (and malformed)
    return path


def test_reads_meta_and_demos_in_numeric_order(tmp_path):
    path = write_libero_file(tmp_path / "put_bowl_demo.hdf5")
    meta = read_hdf5_meta(path)
    assert meta.instruction == "put the bowl on the plate" and meta.num_demos == 4
    assert meta.env_name == "Libero_Tabletop_Manipulation"
    eps = iter_hdf5_episodes(path)
    first = next(eps)
    assert first.episode_id == "put_bowl_demo-demo_0" and first.states.shape == (6, 11)
    assert first.task == "libero_tabletop_manipulation" and first.success
    np.testing.assert_allclose(first.proprio[0], [0, 0, 0, 1, 1, 1, 0.5, 0.5])
    assert [e.seed for e in [next(eps), next(eps)]] == [1, 2]
    with pytest.raises(ValueError, match="demo_10 has no 'states'"):
        next(eps)


def test_import_cleans_resumes_and_validates(tmp_path):
    path = write_libero_file(tmp_path / "demo.hdf5", fail=(1,))
    with h5py.File(path, "a") as f:
        del f["data/demo_10"]
    store = EpisodeStore(tmp_path / "ds", create=True)
    written, skipped, counts = import_hdf5(path, store, task="bowl")
    assert (written, skipped) == (2, 0)
    assert counts.episodes_failed == 1 and counts.steps_noop == 2  # one no-op per kept demo
    assert store.rejected_ids() == ["demo-demo_1"]
    ep = store.read_episode("demo-demo_2")
    assert len(ep) == 4 and ep.kept_index.tolist() == [0, 2, 3, 4] and ep.task == "bowl"
    with h5py.File(path) as f:  # kept rows are exactly the file's rows at kept_index
        np.testing.assert_array_equal(ep.states, f["data/demo_2/states"][:][ep.kept_index])
    assert import_hdf5(path, store)[:2] == (0, 3)  # rerun: everything skipped
    assert validate(store.root)["episodes"] == 2


def test_not_a_robomimic_file(tmp_path):
    path = tmp_path / "x.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("other")
    with pytest.raises(ValueError, match="no /data group"):
        read_hdf5_meta(path)
