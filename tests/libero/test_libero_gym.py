"""icwm/Libero-v0 through gymnasium (needs the extra: pip install -e '.[libero]')."""

import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO extra not installed (pip install -e '.[libero]')")
pytest.importorskip("robosuite", reason="LIBERO extra not installed (robosuite missing)")
gymnasium = pytest.importorskip("gymnasium")

import icwm  # noqa: E402,F401

pytestmark = pytest.mark.libero
TASK = "libero_object:0"


def test_libero_through_gymnasium_make_and_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("icwm/Libero-v0", task=TASK, psi=30.0, image_size=64, render_size=64,
                         render_mode="rgb_array")  # fmt: skip
    space = env.observation_space
    assert set(space) == {"image", "wrist_image", "proprio"}
    assert space["image"].shape == (64, 64, 3)
    obs, info = env.reset(seed=0, options={"init_state": 2})
    assert space.contains(obs) and info["is_success"] is False
    assert env.unwrapped.psi.camera.azimuth_deg == 30.0
    native = env.unwrapped.native
    state = native.get_state()
    np.testing.assert_array_equal(env.render(), obs["image"])
    obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert reward == 0.0 and not terminated and "is_success" in info
    env.reset(options={"init_state": 2})  # the same fixed state again (up to the settling
    np.testing.assert_allclose(native.get_state()[1:], state[1:], atol=1e-2)  # controller)
    env.reset(options={"init_state": 3})
    assert np.abs(native.get_state()[1:] - state[1:]).max() > 1e-2
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_libero_seeded_reset_replays_exactly_after_any_episode():
    """A soft reset must not carry state (the gripper's rate-limited command) over."""
    env = gymnasium.make("icwm/Libero-v0", task=TASK, image_size=64, render_size=64).unwrapped
    close = np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32)
    first = []
    for previous_steps in (0, 6):
        env.reset(seed=7)
        for _ in range(previous_steps):
            env.step(close)  # ends the "episode" with the gripper closing
        env.reset(seed=7)
        first.append(env.step(close)[0])
    for key in first[0]:
        np.testing.assert_array_equal(first[0][key], first[1][key], err_msg=key)
    env.close()


def test_libero_keypoints_space_counts_the_task_objects():
    env = gymnasium.make("icwm/Libero-v0", task=TASK, obs_mode="keypoints", image_size=64,
                         render_size=64)  # fmt: skip
    obs, _ = env.reset(options={"init_state": 0})
    k = 1 + len(env.unwrapped.native.object_names)
    assert env.observation_space["keypoints"].shape == (k, 2) == obs["keypoints"].shape
    assert set(obs) == {"keypoints", "proprio"}
    env.close()
