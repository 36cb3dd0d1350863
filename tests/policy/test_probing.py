"""Active probing at test time (issue checks): targets inside the workspace box and on the
strategy's axes; probing leaves the task's objects where they were and the robot back at
its start pose; the pool has the model's clip layout."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from icwm.envs.probing import sample_probe_target
from icwm.envs.psi import SystemConfig
from icwm.envs.tabletop import TabletopConfig, TabletopEnv
from icwm.policy.icwm_policy import ModelPolicy
from support.policy_toys import tiny_model, tokenizer

LO, HI = np.array([0.1, -0.3, 0.05]), np.array([0.6, 0.3, 0.45])
START = np.array([0.35, 0.05, 0.2, 1.0, 0.0, 0.0, 0.0])  # pos + quat (gripper down)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), strategy=st.sampled_from(["random", "xy", "z", "r"]))
def test_targets_inside_box_and_on_the_strategys_axes(seed, strategy):
    target = sample_probe_target(LO, HI, START, strategy, np.random.default_rng(seed))
    pos, quat = target[:3], target[3:]
    moved_pos = ~np.isclose(pos, START[:3])
    moved_rot = not np.allclose(quat, START[3:])
    assert np.isclose(np.linalg.norm(quat), 1.0)
    if strategy in ("random", "xy", "z"):
        moved = np.flatnonzero(moved_pos)
        inside = (pos >= LO - 1e-12) & (pos <= HI + 1e-12)
        allowed = {"random": [0, 1, 2], "xy": [0, 1], "z": [2]}[strategy]
        assert set(moved) <= set(allowed)
        assert inside[allowed].all()  # the sampled coordinates lie in the box
        assert moved_rot == (strategy == "random")
    else:  # r: orientation only
        assert not moved_pos.any() and moved_rot


def test_unknown_strategy_names_valid_ones():
    with pytest.raises(ValueError, match="random, xy, z, r"):
        sample_probe_target(LO, HI, START, "spiral", np.random.default_rng(0))


IDLE = np.array([0, 0, 0, 0, 0, 0, -1.0])


def _env(task):
    env = TabletopEnv(
        TabletopConfig(task=task, obs_mode="keypoints", psi=SystemConfig().with_azimuth(45))
    )
    env.reset(init_state=3)
    # Re-set the state once so body poses are computed from it: right after reset they lag
    # the state by one physics step (MuJoCo fills xpos before integrating).
    env.set_state(env.get_state())
    return env


@pytest.mark.parametrize("task", ["put_red_block_on_plate", "push_red_block_to_purple_zone"])
@pytest.mark.parametrize("strategy", ["random", "xy"])
def test_probe_leaves_objects_and_state_exactly(task, strategy):
    env = _env(task)
    before_objects, before_ee = env.object_poses(), env.ee_pose()
    policy = ModelPolicy(tiny_model(), tokenizer())
    pool = policy.probe(env, n_probes=8, strategy=strategy, rng=np.random.default_rng(1))
    after = env.object_poses()
    for name, pose in before_objects.items():
        np.testing.assert_array_equal(after[name], pose, err_msg=name)
    np.testing.assert_array_equal(env.ee_pose(), before_ee)
    assert len(pool) == 8 and pool.actions.shape == (8, 5, 7)
    assert pool.start_obs.shape == (8, 9, 2) and pool.end_obs.shape == (8, 9, 2)
    assert SystemConfig.from_dict(pool.psi) == env.psi
    # The clips are real motions: the end-effector keypoint (row 0) moved in most clips.
    ee_shift = np.linalg.norm(pool.end_obs[:, 0] - pool.start_obs[:, 0], axis=-1)
    assert (ee_shift > 1e-3).mean() > 0.5
    assert np.abs(pool.actions).max() <= 1.0


def test_probe_driven_back_never_touches_objects():
    """As on hardware (restore=False, the arm drives back): every object ends where it
    would have been had the arm stayed idle for as many steps (objects settle on their
    own by ~50 um); a touch would move one by millimetres."""
    env = _env("put_red_block_on_plate")
    start, start_ee = env.get_state(), env.ee_pose()
    policy = ModelPolicy(tiny_model(), tokenizer())
    policy.probe(env, n_probes=8, rng=np.random.default_rng(1), restore=False)
    probed, n_steps = env.object_poses(), env.data.time
    env.set_state(start)
    while env.data.time < n_steps - 1e-9:
        env.step(IDLE)
    idle = env.object_poses()
    for name in probed:
        np.testing.assert_allclose(probed[name][:3], idle[name][:3], atol=1e-6, err_msg=name)
    assert np.linalg.norm(probed["red_block"][:3] - idle["red_block"][:3]) < 1e-6
    env.set_state(start)
    policy.probe(env, n_probes=8, rng=np.random.default_rng(1), restore=False)
    assert np.linalg.norm(env.ee_pose()[:3] - start_ee[:3]) < 0.01  # back at the start pose
