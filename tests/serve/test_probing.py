import numpy as np
import pytest

from icwm.client.robot import (
    ORIENT_TILT,
    ORIENT_YAW,
    RobotInterface,
    probe,
    rot_from_rpy,
    rotvec_from_rot,
    sample_probe_target,
    step_toward,
)
from icwm.envs.probe_targets import tool_axis_angle

LO, HI = np.array([-0.3, -0.2, 0.0]), np.array([0.3, 0.2, 0.4])
POSE = np.array([0.05, -0.05, 0.2, 0.1, 0.0, -0.2])


@pytest.mark.parametrize("strategy", ["random", "xy", "z", "r"])
def test_targets_lie_in_the_box_and_follow_the_strategy_axes(strategy):
    rng = np.random.default_rng(0)
    targets = np.stack([sample_probe_target(LO, HI, POSE, strategy, rng) for _ in range(200)])
    moved = np.abs(targets - POSE).max(0) > 1e-9  # which of the 6 axes ever change
    expected = {
        "random": [1, 1, 1, 1, 1, 1],
        "xy": [1, 1, 0, 0, 0, 0],
        "z": [0, 0, 1, 0, 0, 0],
        "r": [0, 0, 0, 1, 1, 1],
    }[strategy]
    np.testing.assert_array_equal(moved, np.array(expected, bool))
    for axis in np.flatnonzero(moved[:3]):
        assert (targets[:, axis] >= LO[axis]).all() and (targets[:, axis] <= HI[axis]).all()
    home = rot_from_rpy(POSE[3:])
    tilts = np.array([tool_axis_angle(rot_from_rpy(t[3:]), home) for t in targets])
    if moved[3]:  # home (here: POSE) composed with a tilt <= ORIENT_TILT, a turn <= ORIENT_YAW
        assert tilts.max() <= ORIENT_TILT + 1e-9 and tilts.max() > 0.8 * ORIENT_TILT
        turns = [np.linalg.norm(rotvec_from_rot(home.T @ rot_from_rpy(t[3:]))) for t in targets]
        assert max(turns) <= ORIENT_TILT + ORIENT_YAW + 1e-9
        assert max(turns) > 0.8 * ORIENT_YAW
    else:
        np.testing.assert_allclose(tilts, 0.0, atol=1e-6)


def test_restricted_strategies_keep_above_the_box_floor():
    low = POSE.copy()
    low[2] = -0.1  # below the floor: an xy probe must not sweep at this height
    target = sample_probe_target(LO + [0, 0, 0.1], HI, low, "xy", np.random.default_rng(0))
    assert target[2] == pytest.approx(0.1)


def test_unknown_strategy_and_bad_box_are_named():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="valid: random, xy, z, r"):
        sample_probe_target(LO, HI, POSE, "spiral", rng)
    with pytest.raises(ValueError, match="lo <= hi"):
        sample_probe_target(HI, LO, POSE, "random", rng)


def test_step_toward_is_a_fixed_increment_and_stops_at_the_target():
    far = POSE + np.array([0.2, 0.1, 0.0, 0, 0, 1.0])
    a = step_toward(POSE, far, (0.05, 0.5), step=0.5)
    assert a.shape == (7,) and a.dtype == np.float32 and a[6] == -1.0
    # Translation and rotation are each capped at the step (in action units).
    assert np.linalg.norm(a[:3]) == pytest.approx(0.5, rel=1e-6)
    assert np.linalg.norm(a[3:6]) == pytest.approx(0.5, rel=1e-6)
    np.testing.assert_allclose(a[:3] / np.linalg.norm(a[:3]), [2 / 5**0.5, 1 / 5**0.5, 0], 1e-6)
    near = POSE + np.array([0.01, 0, 0, 0, 0, 0])  # 0.2 action units away: one short step
    np.testing.assert_allclose(
        step_toward(POSE, near, (0.05, 0.5))[:6], [0.2, 0, 0, 0, 0, 0], atol=1e-6
    )
    # Angles wrap: from yaw 3.1 to -3.1 is a small positive turn, not a 6.2 rad one.
    p0, p1 = np.zeros(6), np.zeros(6)
    p0[5], p1[5] = 3.1, -3.1
    assert 0 < step_toward(p0, p1, (0.05, 0.5))[5] < 0.2


def test_probe_records_clips_and_returns_home(point_robot):
    assert isinstance(point_robot, RobotInterface)
    frames = []
    start, actions, end = probe(
        point_robot,
        "image",
        n_probes=6,
        clip_steps=3,
        seed=1,
        on_frame=lambda o, a, e: frames.append((a is None, e)),
    )
    assert start.shape == (6, 16, 16, 3) and end.shape == start.shape
    assert actions.shape == (6, 3, 7) and len(point_robot.moves) == 18
    np.testing.assert_array_equal(np.stack(point_robot.moves), actions.reshape(-1, 7))
    np.testing.assert_array_equal(point_robot.pose, point_robot.home_pose)
    # Probes chain (each starts where the last ended), so the image changes between clips.
    assert (start[1:] == end[:-1]).all()
    assert frames[:4] == [(True, False), (False, False), (False, False), (False, True)]
    assert len(frames) == 6 * 4
    with pytest.raises(KeyError, match="no 'keypoints'"):
        probe(point_robot, "keypoints", n_probes=1)
