"""collect / render / validate / info end to end on the tabletop env (tiny sizes)."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from icwm.data.commands import CollectConfig, InfoConfig, ValidateConfig, collect, info, validate
from icwm.data.rendering import RenderConfig, render
from icwm.data.store import EpisodeStore
from icwm.envs.psi import SystemConfig, camera_rig

TASK = "put_red_block_on_plate"


def test_replay_from_another_view_reproduces_the_trajectory(tmp_path):
    from icwm.envs.experts import expert_for
    from icwm.envs.tabletop import TabletopConfig, TabletopEnv

    # A live expert run watched through camera az=30: the reference states and frames.
    psi30 = SystemConfig().with_azimuth(30)
    env = TabletopEnv(TabletopConfig(task=TASK, image_size=64, psi=psi30))
    obs, _ = env.reset(seed=3)
    expert = expert_for(env)
    live_state, live_img, live_kp = [], [], []
    for _ in range(env.max_steps):
        live_state.append(env.get_state())
        live_img.append(obs["image"])
        live_kp.append(env.keypoints(psi30.camera))
        # float32, as stored: collect steps with the stored action so that replay is exact
        obs, _, term, trunc, _ = env.step(np.float32(expert.act(env)))
        if term or trunc:
            break
    # Collected through the default camera (az=90, no images), then rendered from 30 and 90.
    root = tmp_path / "ds"
    collect(CollectConfig(out=str(root), tasks=TASK, episodes=1, seed_start=3))
    render(RenderConfig(path=str(root), azimuths="30,90", image_size=64, workers=1))
    store = EpisodeStore(root)
    (eid,) = store.episode_ids()
    ep = store.read_episode(eid)
    kept = ep.kept_index
    assert len(kept) > 10
    # Same trajectory: the recorded states are the live run's, and replaying the recorded
    # actions from the same reset reproduces them exactly.
    np.testing.assert_array_equal(ep.states, np.array(live_state)[kept])
    env.reset(seed=3)
    for t in range(len(kept) - 1):
        assert kept[t + 1] == kept[t] + 1  # no no-op steps in this expert run
        np.testing.assert_array_equal(env.get_state(), ep.states[t])
        env.step(ep.actions[t])
    # Rendering from 30 shows what the live camera at 30 saw. The live frames lag by one
    # physics substep (mj_step leaves the kinematics of the previous substep), so allow
    # millimetres: keypoints within 5e-3 of the image half-width, pixels nearly equal.
    kp = store.view_array(eid, psi30.key, "keypoints")[...]
    np.testing.assert_allclose(kp, np.array(live_kp)[kept], atol=5e-3)
    img = store.view_array(eid, psi30.key, "rgb")[...].astype(float)
    assert np.abs(img - np.array(live_img)[kept]).mean() < 2.0
    # The other view shows the same states from elsewhere: the end-effector moves in both.
    kp90 = store.view_array(eid, SystemConfig().key, "keypoints")[...]
    assert np.abs(kp90 - kp).max() > 0.1
    assert np.ptp(kp90[:, 0], axis=0).max() > 0.05 and np.ptp(kp[:, 0], axis=0).max() > 0.05


def _render_cmd(root):
    return [sys.executable, "-m", "icwm", "data", "render", "--path", str(root),
            "--azimuths", "30,60,240", "--image-size", "64", "--workers", "1"]  # fmt: skip


def _snapshot(store: EpisodeStore) -> dict[str, np.ndarray]:
    out = {}
    for e in store.episode_ids():
        out[f"{e}/actions"] = store.read_actions(e)
        for k in store.view_keys(e):
            out[f"{e}/{k}/rgb"] = store.view_array(e, k, "rgb")[...]
            out[f"{e}/{k}/kp"] = store.view_array(e, k, "keypoints")[...]
    return out


def test_render_resumes_after_kill_to_the_same_dataset(tmp_path):
    import shutil

    a, b = tmp_path / "a", tmp_path / "b"
    collect(CollectConfig(out=str(a), tasks=TASK, episodes=4))
    shutil.copytree(a, b)
    render(RenderConfig(path=str(a), azimuths="30,60,240", image_size=64, workers=1))
    store_b = EpisodeStore(b)
    proc = subprocess.Popen(_render_cmd(b), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if sum(len(store_b.view_keys(e)) for e in store_b.episode_ids()) >= 3:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_views = sum(len(store_b.view_keys(e)) for e in store_b.episode_ids())
    assert 0 < n_views < 12, f"kill landed at {n_views} of 12 views; not mid-run"
    with pytest.raises(SystemExit):  # an interrupted dataset is incomplete, never corrupt
        validate(ValidateConfig(path=str(b), views=tuple(p.key for p in camera_rig("30,60,240"))))
    render(RenderConfig(path=str(b), azimuths="30,60,240", image_size=64, workers=2))
    snap_a, snap_b = _snapshot(EpisodeStore(a)), _snapshot(store_b)
    assert snap_a.keys() == snap_b.keys() and len(snap_a) == 4 * (1 + 3 * 2)
    for k in snap_a:
        np.testing.assert_array_equal(snap_a[k], snap_b[k], err_msg=k)
    assert not list(b.rglob(".tmp-*"))
    validate(ValidateConfig(path=str(b)))


def test_collect_resumes_and_reports(tmp_path, capsys):
    root = tmp_path / "ds"
    counts = collect(CollectConfig(out=str(root), tasks="reach_red_block", episodes=2))
    assert counts.episodes_in == 2
    counts = collect(CollectConfig(out=str(root), tasks="reach_red_block", episodes=3))
    assert counts.episodes_in == 1  # the first two seeds are skipped
    out = capsys.readouterr().out
    assert "2 already done" in out and "no-op steps dropped" in out
    info(InfoConfig(path=str(root)))
    assert "episodes  3" in capsys.readouterr().out


def test_probe_pools_per_view_feed_the_dataset(tmp_path, capsys):
    from icwm.data.dataset import DatasetConfig, DemoDataset
    from icwm.data.rendering import ProbeConfig, probe

    root = tmp_path / "ds"
    collect(CollectConfig(out=str(root), tasks="reach_red_block", episodes=2))
    render(RenderConfig(path=str(root), azimuths="30,240", modes="keypoints", workers=1))
    cfg = ProbeConfig(path=str(root), azimuths="30,240", n_probes=6, modes="keypoints", workers=1)
    assert probe(cfg) == 2
    assert probe(cfg) == 0  # resume: both pools exist
    store = EpisodeStore(root)
    for psi in camera_rig("30,240"):
        pool = store.read_probes("random", psi.key, "keypoints")
        assert SystemConfig.from_dict(pool.psi) == psi and pool.actions.shape == (6, 5, 7)
        assert np.abs(pool.end_obs[:, 0] - pool.start_obs[:, 0]).max() > 0.01  # the EE moved
    ds = DemoDataset(DatasetConfig(path=str(root), views="stored", obs_mode="keypoints",
                                   context_source="probes"))  # fmt: skip
    s = ds[0]
    pool = store.read_probes("random", s["psi_key"], "keypoints")
    for clip in s["context_start"].numpy():  # every context clip is from its own view's pool
        assert any(np.array_equal(clip, p) for p in pool.start_obs)


def test_probe_pools_span_scenes_in_the_demos_layout(tmp_path):
    """A pool is recorded over n_probes / probes_per_scene scenes (a pool of one scene shows
    one object layout per view), laid out as the demos were (disc), from the home pose; the
    motions are simulated once and every view renders them (the same actions in each pool),
    and the pools do not depend on the number of workers."""
    from icwm.data.rendering import ProbeConfig, probe
    from icwm.envs.tabletop import TabletopConfig, TabletopEnv

    pools = {}
    for workers in (1, 2):
        root = tmp_path / f"ds{workers}"
        collect(CollectConfig(out=str(root), tasks="reach_red_block", episodes=1, layout="disc",
                              start_spread_m=0.08))  # fmt: skip
        probe(ProbeConfig(path=str(root), azimuths="30,240", n_probes=5, probes_per_scene=2,
                          modes="keypoints", workers=workers))  # fmt: skip
        store = EpisodeStore(root)
        pools[workers] = [
            store.read_probes("random", p.key, "keypoints") for p in camera_rig("30,240")
        ]
    for one, two in zip(pools[1], pools[2], strict=True):  # workers do not change a pool
        for field in ("start_obs", "actions", "end_obs"):
            np.testing.assert_array_equal(getattr(one, field), getattr(two, field))
    at30, at240 = pools[1]
    assert at30.actions.shape == (5, 5, 7)
    np.testing.assert_array_equal(at30.actions, at240.actions)  # one simulation, two views
    assert not np.allclose(at30.start_obs, at240.start_obs)
    objects = at30.start_obs[:, 1:]  # [5, n_objects, 2]: static within a scene
    moved = np.abs(np.diff(objects, axis=0)).reshape(4, -1).max(axis=1)  # between clips
    assert moved[0] < 1e-3 and moved[2] < 1e-3  # clips 0-1, 2-3: one scene each
    assert moved[1] > 0.02 and moved[3] > 0.02  # scenes 0, 1, 2: new layouts
    psi = camera_rig("30")[0]
    env = TabletopEnv(TabletopConfig(task="reach_red_block", obs_mode="keypoints", psi=psi,
                                     layout="disc"))  # fmt: skip
    for scene, first in enumerate((0, 2, 4)):  # each scene's first clip starts at its reset
        start, _ = env.reset(seed=scene)
        assert np.allclose(at30.start_obs[first], start["keypoints"], atol=1e-5)


def test_a_resume_with_other_settings_is_refused_and_overwrite_starts_afresh(tmp_path):
    import json

    from icwm.data.store import DatasetError

    root = tmp_path / "ds"
    collect(CollectConfig(out=str(root), tasks="reach_red_block", episodes=1))
    more = CollectConfig(out=str(root), tasks="reach_red_block", episodes=2)
    other = dataclasses.replace(more, distractors=2, start_spread_m=0.1)
    with pytest.raises(DatasetError, match=r"distractors: 0 -> 2, start_spread_m: 0.0 -> 0.1"):
        collect(other)
    assert len(EpisodeStore(root).episode_ids()) == 1  # refused before any work
    # A dataset written before settings were recorded: its episodes' own settings count.
    manifest = root / "icwm_dataset.json"
    meta = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({k: v for k, v in meta.items() if k != "settings"}))
    with pytest.raises(DatasetError, match="distractors: 0 -> 2"):
        collect(other)
    collect(more)  # same settings: resumes
    collect(dataclasses.replace(other, overwrite=True))
    store = EpisodeStore(root)
    assert len(store.episode_ids()) == 2
    assert all(store.meta(e)["env"]["distractors"] == 2 for e in store.episode_ids())
    # render: another image size (or modes) into views that exist is refused, too
    render(RenderConfig(path=str(root), azimuths="30", modes="keypoints", image_size=64))
    bigger = RenderConfig(path=str(root), azimuths="60", modes="keypoints", image_size=96)
    with pytest.raises(DatasetError, match="image_size: 64 -> 96"):
        render(bigger)
    render(dataclasses.replace(bigger, overwrite=True, workers=1))
    assert EpisodeStore(root).all_view_keys() == [camera_rig("60")[0].key]
