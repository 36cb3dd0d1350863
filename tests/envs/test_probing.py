import numpy as np
import pytest

from icwm.envs import make_env
from icwm.envs.probing import PROBE_STRATEGIES, probe_actions, run_probe, sample_probe_target
from icwm.envs.psi import Morphology, SystemConfig


@pytest.fixture(scope="module")
def env():
    return make_env(task="put_green_block_in_bin", obs_mode="keypoints")


def test_strategies_vary_only_their_components():
    rng = np.random.default_rng(0)
    lo, hi = np.array([0.1, -0.3, 0.1]), np.array([0.5, 0.3, 0.4])
    cur = np.array([0.3, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0])
    for _ in range(20):
        t = {s: sample_probe_target(lo, hi, cur, s, rng) for s in PROBE_STRATEGIES}
        assert np.all(t["random"][:3] >= lo) and np.all(t["random"][:3] <= hi)
        assert not np.allclose(t["random"][3:], cur[3:])
        np.testing.assert_array_equal(t["xy"][2:], cur[2:])
        assert not np.allclose(t["xy"][:2], cur[:2])
        np.testing.assert_array_equal(t["z"][[0, 1, 3, 4, 5, 6]], cur[[0, 1, 3, 4, 5, 6]])
        np.testing.assert_array_equal(t["r"][:3], cur[:3])
        assert abs(np.linalg.norm(t["r"][3:]) - 1) < 1e-9
    with pytest.raises(ValueError, match="random, xy, z, r"):
        sample_probe_target(lo, hi, cur, "spiral", rng)  # type: ignore[arg-type]


def test_probe_actions_are_fixed_steps_toward_the_target(env):
    env.reset(seed=0)
    pose = env.ee_pose()
    target = pose.copy()
    target[:3] += [0.2, 0.0, 0.0]
    acts = probe_actions(env, target, n_steps=5, step_size=0.5)
    assert acts.shape == (5, 7)
    np.testing.assert_allclose(acts[:, 0], 0.5)  # 2.5 cm each, 12.5 cm < 20 cm: not reached
    np.testing.assert_allclose(acts[:, 1:6], 0.0, atol=1e-9)
    near = pose.copy()
    near[:3] += [0.03, 0.0, 0.0]
    acts = probe_actions(env, near, n_steps=3, step_size=0.5)
    np.testing.assert_allclose(acts[:, 0], [0.5, 0.1, 0.0], atol=1e-9)


@pytest.mark.parametrize("spacer", [0.0, 0.08])
def test_probing_leaves_the_task_undisturbed(spacer):
    env = make_env(
        task="put_green_block_in_bin",
        obs_mode="keypoints",
        psi=SystemConfig(morphology=Morphology(spacer_m=spacer)),
    )
    env.reset(seed=4)
    before, pose0 = env.object_poses(), env.ee_pose()
    clips = run_probe(env, n_probes=8, strategy="random", rng=np.random.default_rng(1),
                      restore=False)  # fmt: skip
    assert len(clips) == 8
    for start, actions, end in clips:
        assert actions.shape == (5, 7) and start["keypoints"].shape == end["keypoints"].shape
    after = env.object_poses()
    for name in before:
        np.testing.assert_allclose(after[name], before[name], atol=1e-4, err_msg=name)
    np.testing.assert_allclose(env.ee_pose()[:3], pose0[:3], atol=5e-3)
    # The clips actually moved the end-effector (they carry information).
    moved = [np.abs(e["keypoints"][0] - s["keypoints"][0]).max() for s, _, e in clips]
    assert np.median(moved) > 0.02


def test_restore_is_exact(env):
    env.reset(seed=2)
    state = env.get_state()
    run_probe(env, n_probes=3, strategy="z", rng=np.random.default_rng(0))
    np.testing.assert_array_equal(env.get_state(), state)
