"""LIBERO backend smoke test (needs the extra: pip install -e '.[libero]')."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO extra not installed (pip install -e '.[libero]')")
pytest.importorskip("robosuite", reason="LIBERO extra not installed (robosuite missing)")

from icwm.envs import make_env  # noqa: E402
from icwm.envs.psi import CameraConfig  # noqa: E402

pytestmark = pytest.mark.libero
TASK = "libero_object:0"


@pytest.fixture(scope="module")
def env():
    e = make_env("libero", task=TASK, image_size=64, render_size=64, wrist_camera=True)
    yield e
    e.close()


def test_task_registry_and_backend():
    from icwm.eval.libero_backend import LiberoBackend

    b = LiberoBackend()
    tasks = b.tasks("object")
    assert len(tasks) == 10 and tasks[0] == TASK
    assert b.n_init_states(TASK) == 50
    assert [b.max_steps(t) for t in ("libero_spatial:0", TASK, "libero_goal:0", "libero_10:0")] == [
        220, 280, 300, 520,
    ]  # fmt: skip
    assert "alphabet soup" in b.instruction(TASK)
    with pytest.raises(ValueError, match="unknown LIBERO suite"):
        b.tasks("libero_object-3")


def test_two_azimuths_differ_and_objects_stay(env):
    obs, info = env.reset(init_state=0)
    assert obs["image"].shape == (64, 64, 3) and obs["wrist_image"].shape == (64, 64, 3)
    assert obs["proprio"].shape == (8,) and not info["success"]
    poses0 = env.object_poses()
    state0 = env.get_state()
    views = env.render_views([CameraConfig(azimuth_deg=30.0), CameraConfig(azimuth_deg=240.0)])
    assert views.shape == (2, 64, 64, 3)
    assert np.abs(views[0].astype(int) - views[1]).mean() > 5.0
    env.set_camera(CameraConfig(azimuth_deg=90.0))
    moved = env.observe()["image"]
    assert np.abs(moved.astype(int) - obs["image"]).mean() > 5.0
    env.set_camera(CameraConfig(azimuth_deg=0.0))
    np.testing.assert_array_equal(env.observe()["image"], obs["image"])  # back exactly
    for name, pose in env.object_poses().items():
        np.testing.assert_array_equal(pose, poses0[name])
    np.testing.assert_array_equal(env.get_state(), state0)


def test_twenty_policy_steps_and_workspace(env):
    obs, _ = env.reset(init_state=1)
    lo, hi = env.workspace_bounds()
    assert np.all(hi - lo > 0.1), (lo, hi)
    start = env.ee_pose()[:3]
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.concatenate([rng.uniform(-0.3, 0.3, 3), np.zeros(3), [-1.0]])
        a[0] = 0.6  # a net motion along +x
        obs, reward, term, trunc, info = env.step(a)
    assert env.steps == 20 and obs["image"].shape == (64, 64, 3)
    assert env.ee_pose()[0] - start[0] > 0.05  # OSC moved the end-effector along +x
    kp = env.keypoints(env.psi.camera)
    assert kp.shape == (1 + len(env.object_names), 2) and np.all(np.abs(kp) < 1.2)


def test_replay_recorded_episode_from_another_view(env, tmp_path):
    from icwm.data.hdf5 import iter_hdf5_episodes
    from icwm.data.libero import ReplayConfig, replay, replay_demo, write_robomimic_hdf5

    env.reset(init_state=2)
    rng = np.random.default_rng(1)
    states, actions, proprio = [], [], []
    for t in range(15):
        a = np.concatenate([rng.uniform(-0.5, 0.5, 3), np.zeros(3), [-1.0]])
        if t in (0, 7):
            a[:] = [0, 0, 0, 0, 0, 0, -1]  # no-ops: cleaning drops them
        states.append(env.get_state())
        proprio.append(env.proprio())
        actions.append(a.astype(np.float32))
        env.step(a)
    demo = {"states": np.array(states), "actions": np.array(actions),
            "proprio": np.array(proprio), "success": False}  # fmt: skip
    path = write_robomimic_hdf5(tmp_path / "demo.hdf5", env.spec, [demo])
    ep = next(iter_hdf5_episodes(path))  # the data layer's reader understands the file
    assert ep.states.shape == demo["states"].shape and ep.actions.shape == (15, 7)

    r = replay_demo(env, demo["states"], demo["actions"])
    assert len(r["actions"]) == 13 and list(r["kept_index"][:2]) == [1, 2]
    view = env.render_views([CameraConfig(azimuth_deg=270.0)])[0]  # last replayed state
    assert view.shape == (64, 64, 3) and view.std() > 5
    env.set_state(r["states"][0])
    first = env.render_views([CameraConfig(azimuth_deg=270.0)])[0]
    assert np.abs(first.astype(int) - view).mean() > 0  # the arm moved between them

    # The file-level job keeps successful replays only: this random one is rejected.
    from icwm.data.store import EpisodeStore

    replay(ReplayConfig(files=(str(path),), out=str(tmp_path / "ds"), task=TASK,
                        azimuths="90", image_size=32, render_size=32, workers=1))  # fmt: skip
    store = EpisodeStore(str(tmp_path / "ds"))
    assert store.episode_ids() == [] and store.rejected_ids() == ["demo-demo_0"]


def test_multisampling_is_off_for_small_renders_and_the_image_keeps_its_content(env):
    """At render_size <= 128 the offscreen context is remade without multisampling (half a
    frame's cost on Mesa); the picture is the same scene with harder edges. An explicit
    ``multisample`` wins, and the paper's sizes keep the scene's own 4 samples."""
    from icwm.envs.libero.env import LiberoConfig, LiberoEnv

    assert env._sim.model._model.vis.quality.offsamples == 0
    env.reset(init_state=0)
    aliased = env.render_views([CameraConfig(azimuth_deg=30.0)])[0].astype(int)
    smooth_env = LiberoEnv(
        LiberoConfig(task=TASK, image_size=64, render_size=64, wrist_camera=False, multisample=4)
    )
    try:
        assert smooth_env._sim.model._model.vis.quality.offsamples == 4
        smooth_env.reset(init_state=0)
        smooth = smooth_env.render_views([CameraConfig(azimuth_deg=30.0)])[0].astype(int)
        samples = smooth_env._sim.model._model.vis.quality
        smooth_env.reconfigure(dataclasses.replace(smooth_env.cfg, multisample=None))
        assert samples.offsamples == 0  # reconfigured to 64 px: off
        again = smooth_env.render_views([CameraConfig(azimuth_deg=30.0)])[0].astype(int)
        np.testing.assert_array_equal(again, aliased)  # the same picture as a 64 px scene's
        smooth_env.reconfigure(dataclasses.replace(smooth_env.cfg, render_size=256))
        assert samples.offsamples == 4  # the paper's size: the scene's own again
    finally:
        smooth_env.close()
    diff = np.abs(aliased - smooth)
    assert 0 < diff.mean() < 10, diff.mean()  # edges differ, the scene does not
    assert aliased.std() > 20  # a real picture, not a cleared buffer
    assert LiberoConfig(task=TASK, render_size=256).offscreen_samples() is None
    assert LiberoConfig(task=TASK, render_size=128).offscreen_samples() == 0
    assert LiberoConfig(task=TASK, render_size=256, multisample=0).offscreen_samples() == 0
    with pytest.raises(ValueError, match="multisample"):
        LiberoConfig(task=TASK, multisample=-1)
