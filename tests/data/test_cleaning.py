"""OpenVLA no-op filter on hand-made action sequences."""

from __future__ import annotations

import numpy as np

from icwm.data.cleaning import CleaningCounts, clean_episode, noop_keep_indices

OPEN, CLOSE = -1.0, 1.0


def seq(*rows):
    """rows of (motion, gripper): motion 0 means a zero move, 1 a real move along x."""
    return np.array([[m, 0, 0, 0, 0, 0, g] for m, g in rows], dtype=np.float32)


def test_motionless_steps_with_unchanged_gripper_are_dropped():
    a = seq((1, OPEN), (0, OPEN), (0, OPEN), (1, OPEN), (0, OPEN))
    assert noop_keep_indices(a).tolist() == [0, 3]


def test_gripper_change_keeps_the_motionless_step():
    a = seq((1, OPEN), (0, CLOSE), (0, CLOSE), (1, CLOSE))
    assert noop_keep_indices(a).tolist() == [0, 1, 3]


def test_comparison_is_with_last_kept_step_not_previous_raw_step():
    # Step 0 is motionless with no kept step before it: dropped. Step 1 is motionless and
    # its gripper differs from the previous *raw* step 0, but there is still no kept step
    # to differ from, so it is dropped too (a previous-raw-step rule would keep it).
    a = seq((0, OPEN), (0, CLOSE), (1, CLOSE), (0, CLOSE), (0, OPEN), (0, OPEN), (1, OPEN))
    # step 3: same gripper as kept step 2 -> drop; step 4: opens -> keep; step 5: same as
    # kept step 4 -> drop; step 6 moves -> keep.
    assert noop_keep_indices(a).tolist() == [2, 4, 6]


def test_first_motionless_step_is_dropped_whatever_the_gripper():
    a = seq((0, CLOSE), (0, OPEN), (1, OPEN))
    # step 0: no kept step yet -> dropped; step 1: no kept step yet -> dropped
    assert noop_keep_indices(a).tolist() == [2]


def test_threshold_is_on_the_motion_norm():
    a = np.zeros((3, 7), np.float32)
    a[0, :6] = 1.0
    a[1, :6] = 0.5e-4 / np.sqrt(6)  # norm 5e-5 < 1e-4: no-op
    a[2, :6] = 2e-4 / np.sqrt(6)  # norm 2e-4: a move
    assert noop_keep_indices(a).tolist() == [0, 2]


def test_failed_episode_is_dropped_and_counted():
    a = seq((1, OPEN), (0, OPEN))
    keep, counts = clean_episode(a, success=False)
    assert keep is None and counts == CleaningCounts(episodes_in=1, episodes_failed=1)
    keep, counts2 = clean_episode(a, success=True)
    assert keep.tolist() == [0] and counts2.steps_noop == 1 and counts2.steps_in == 2
    total = counts + counts2
    assert (total.episodes_in, total.episodes_failed, total.steps_noop) == (2, 1, 1)
    assert "1 failed" in total.summary()
