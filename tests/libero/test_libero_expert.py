"""Slow: the scripted expert solves a libero_object task; its demo replays into a
multi-view dataset (OpenVLA cleaning), as official LIBERO files would."""

import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO extra not installed (pip install -e '.[libero]')")

pytestmark = [pytest.mark.libero, pytest.mark.slow]


def test_expert_succeeds_and_its_demo_replays_from_two_views(tmp_path):
    from icwm.data.libero import (
        ReplayConfig,
        replay,
        run_expert_episode,
        write_robomimic_hdf5,
    )  # fmt: skip
    from icwm.data.store import EpisodeStore
    from icwm.envs.libero.env import LiberoConfig, LiberoEnv

    env = LiberoEnv(LiberoConfig(task="libero_object:0", obs_mode="state"))
    demo = run_expert_episode(env, 0)
    assert demo["success"], "expert failed on libero_object:0, init state 0"
    assert len(demo["actions"]) < env.max_steps
    path = write_robomimic_hdf5(tmp_path / "soup_demo.hdf5", env.spec, [demo])
    env.close()

    out = tmp_path / "ds"
    cfg = ReplayConfig(files=(str(path),), out=str(out), task="libero_object:0",
                       azimuths="30,240", image_size=32, render_size=32, workers=1)  # fmt: skip
    replay(cfg)
    store = EpisodeStore(str(out))
    assert store.episode_ids() == ["soup_demo-demo_0"]
    assert store.meta("soup_demo-demo_0")["success"]
    assert replay(cfg) == 0  # resumes: nothing left to do
    from icwm.data.store import info, open_array

    summary = info(str(out))
    assert len(summary["views"]) == 2 and summary["steps"] > 50
    views = store.episode_dir("soup_demo-demo_0") / "views"
    a, b = (open_array(views / key / "images")[...] for key in sorted(summary["views"]))
    assert a.shape == b.shape == (summary["steps"], 32, 32, 3)
    assert np.abs(a.astype(int) - b).mean() > 5.0  # two viewpoints, one trajectory
