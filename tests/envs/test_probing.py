import numpy as np
import pytest

from icwm.envs import make_env
from icwm.envs.controller import rot_from_quat
from icwm.envs.probe_targets import tool_axis_angle
from icwm.envs.probing import (
    PROBE_STRATEGIES,
    probe_actions,
    run_probe,
    sample_probe_target,
    strategy_tilt,
)
from icwm.envs.psi import Morphology, SystemConfig
from icwm.geometry import rot_from_rpy, rpy_from_rot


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
        np.testing.assert_allclose(t["xy"][2:], cur[2:], atol=1e-12)
        assert not np.allclose(t["xy"][:2], cur[:2])
        np.testing.assert_allclose(t["z"][[0, 1, 3, 4, 5, 6]], cur[[0, 1, 3, 4, 5, 6]], atol=1e-12)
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


# LIBERO's Panda points down with a half turn about a horizontal axis (what reset gives).
PANDA_DOWN = np.array([0.02, -0.707, -0.707, 0.02]) / np.linalg.norm([0.02, -0.707, -0.707, 0.02])


@pytest.mark.parametrize("home", [np.array([1.0, 0, 0, 0]), PANDA_DOWN])
@pytest.mark.parametrize("strategy", PROBE_STRATEGIES)
def test_orientations_are_small_tilts_of_home_and_agree_with_the_client(home, strategy):
    """Whatever home's absolute orientation, targets keep the tool axis within the
    strategy's tilt of home's (never near the identity when home is not), and the
    robot-side client (numpy only, roll-pitch-yaw poses) draws the same targets."""
    from icwm.client.robot import sample_probe_target as client_target

    lo, hi = np.array([0.1, -0.3, 0.1]), np.array([0.5, 0.3, 0.4])
    cur = np.concatenate([[0.3, 0.0, 0.2], home])
    cur_rpy = np.concatenate([cur[:3], rpy_from_rot(rot_from_quat(home))])
    tilts = []
    for seed in range(100):
        t = sample_probe_target(lo, hi, cur, strategy, np.random.default_rng(seed), home)
        c = client_target(lo, hi, cur_rpy, strategy, np.random.default_rng(seed))
        np.testing.assert_allclose(c[:3], t[:3], atol=1e-12)
        np.testing.assert_allclose(rot_from_rpy(c[3:]), rot_from_quat(t[3:]), atol=1e-9)
        tilts.append(tool_axis_angle(rot_from_quat(t[3:]), rot_from_quat(home)))
    assert max(tilts) <= strategy_tilt(strategy) + 1e-9
    if strategy_tilt(strategy):
        assert max(tilts) > 0.8 * strategy_tilt(strategy)


@pytest.mark.parametrize("strategy", PROBE_STRATEGIES)
def test_every_tabletop_probe_keeps_the_tool_axis_near_home(strategy):
    """Closed loop on the tabletop: the measured tool axis stays within the strategy's
    tilt of home's at every step of every probe (plus the controller's tracking error,
    ~2 degrees while it translates)."""
    env = make_env(task="put_green_block_in_bin", obs_mode="keypoints")
    env.reset(seed=3)
    angles = tool_axis_angles_while_probing(env, strategy, n_probes=10)
    assert len(angles) == 10 * 5
    assert max(angles) <= strategy_tilt(strategy) + 0.06
    if strategy_tilt(strategy):
        assert max(angles) > 0.5 * strategy_tilt(strategy)


def tool_axis_angles_while_probing(env, strategy: str, n_probes: int) -> list[float]:
    """Run a probe on ``env`` and return the tool axis's angle (rad) from home's after
    every control step (the env's step is wrapped for the run)."""
    home = rot_from_quat(env.home_quat())
    angles, step = [], env.step

    def recording_step(action):
        out = step(action)
        angles.append(tool_axis_angle(rot_from_quat(env.ee_pose()[3:]), home))
        return out

    env.step = recording_step
    try:
        run_probe(env, n_probes=n_probes, strategy=strategy, rng=np.random.default_rng(2))
    finally:
        del env.step
    return angles
