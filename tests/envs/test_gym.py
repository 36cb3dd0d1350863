"""The Gymnasium wrappers: registration, spaces, seeding, init states, vector envs."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import icwm  # noqa: E402,F401  (registers the ids)
from icwm.envs.gym import TabletopGymEnv  # noqa: E402
from icwm.envs.psi import SystemConfig  # noqa: E402
from icwm.envs.tabletop import TabletopConfig, TabletopEnv  # noqa: E402

TASK = "reach_red_block"


def test_registered_after_import_icwm_and_by_module_prefix(tmp_path):
    code = (
        "import sys, gymnasium\n"
        "assert 'icwm/Tabletop-v0' not in gymnasium.registry\n"
        "e = gymnasium.make('icwm:icwm/Tabletop-v0', task='reach_red_block')\n"
        "print(type(e.unwrapped).__name__, sorted(k for k in gymnasium.registry if 'icwm' in k))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "TabletopGymEnv ['icwm/Libero-v0', 'icwm/Tabletop-v0']" in out.stdout
    # import icwm first, gymnasium after: the one-shot hook registers on gymnasium's import
    code = (
        "import sys, icwm\n"
        "assert 'gymnasium' not in sys.modules\n"
        "import gymnasium\n"
        "print('icwm/Tabletop-v0' in gymnasium.registry)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


@pytest.mark.parametrize("obs_mode", ["keypoints", "rgb"])
def test_passes_gymnasium_env_checker(obs_mode):
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("icwm/Tabletop-v0", task=TASK, psi=60.0, obs_mode=obs_mode,
                         image_size=64, render_mode="rgb_array").unwrapped  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=False)
    # Keypoints are unbounded (a point off the image leaves [-1, 1]); nothing else warns.
    allowed = ("minimum value is -infinity", "maximum value is infinity")
    left = [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)]
    assert not left
    env.close()


def test_matches_the_native_env_from_a_fixed_initial_state():
    psi = SystemConfig().with_azimuth(225.0)
    env = gymnasium.make("icwm/Tabletop-v0", task=TASK, psi=psi.to_dict(), obs_mode="keypoints")
    native = TabletopEnv(TabletopConfig(task=TASK, obs_mode="keypoints", psi=psi))
    obs, info = env.reset(seed=3, options={"init_state": 4})
    ref, _ = native.reset(init_state=4)
    assert env.observation_space.contains(obs) and env.unwrapped.psi == psi
    np.testing.assert_array_equal(obs["keypoints"], ref["keypoints"])
    assert info["is_success"] is False
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, 7).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(a)
        ref = native.step(a)[0]
        np.testing.assert_array_equal(obs["proprio"], ref["proprio"])
    assert env.unwrapped.native.get_state().tolist() == native.get_state().tolist()
    with pytest.raises(ValueError, match="valid: init_state"):
        env.reset(options={"init_stat": 1})
    env.close()
    native.close()


def test_scripted_expert_succeeds_and_terminates_with_is_success():
    from icwm.envs.experts import expert_for

    env = TabletopGymEnv(TASK, obs_mode="keypoints")
    obs, _ = env.reset(options={"init_state": 0})
    expert = expert_for(env.native)
    for _ in range(env.native.max_steps):
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    assert terminated and not truncated and reward == 1.0 and info["is_success"]
    env.close()


def test_seeded_resets_are_reproducible_and_unseeded_ones_vary():
    env = TabletopGymEnv(TASK, obs_mode="keypoints")
    a = env.reset(seed=11)[0]["keypoints"]
    a2 = env.reset()[0]["keypoints"]
    b = env.reset(seed=11)[0]["keypoints"]
    b2 = env.reset()[0]["keypoints"]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a2, b2)
    assert not np.array_equal(a, a2)
    env.close()


def test_render_is_the_psi_camera_image():
    env = TabletopGymEnv(TASK, psi=90.0, obs_mode="rgb", image_size=64, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    np.testing.assert_array_equal(frame, obs["image"])
    assert TabletopGymEnv(TASK, obs_mode="keypoints").render() is None
    kp_env = TabletopGymEnv(TASK, psi=90.0, obs_mode="keypoints", image_size=64,
                            render_mode="rgb_array")  # fmt: skip
    kp_env.reset(seed=0)
    np.testing.assert_array_equal(kp_env.render(), frame)  # same state, same camera
    with pytest.raises(ValueError, match="render_mode"):
        TabletopGymEnv(TASK, render_mode="human")
    with pytest.raises(TypeError, match="psi must be"):
        TabletopGymEnv(TASK, psi="45")
    env.close()
    kp_env.close()


def test_sync_vector_env_runs_two_views():
    from gymnasium.vector import SyncVectorEnv

    envs = SyncVectorEnv(
        [
            lambda az=az: gymnasium.make(
                "icwm/Tabletop-v0", task=TASK, psi=az, obs_mode="keypoints"
            )  # fmt: skip
            for az in (30.0, 210.0)
        ]
    )
    obs, info = envs.reset(seed=[5, 5])
    assert obs["keypoints"].shape == (2, 9, 2) and obs["proprio"].shape == (2, 8)
    # same layout, opposite cameras: the end-effector appears mirrored in u
    assert not np.allclose(obs["keypoints"][0], obs["keypoints"][1])
    np.testing.assert_array_equal(obs["proprio"][0], obs["proprio"][1])
    actions = np.zeros((2, 7), np.float32)
    obs, reward, term, trunc, info = envs.step(actions)
    assert reward.shape == (2,) and info["is_success"].tolist() == [False, False]
    envs.close()
