import math

import numpy as np
import pytest

from icwm.client.ur5e import UR5E, ee_pose, forward_kinematics, workspace_box

PI = math.pi

# Hand-checked flange positions. With T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i):
# q = 0: frame 1 has z1 = -y0 (alpha1 = +90 deg); a2 and a3 run along x0, so x = a2 + a3 =
#   -0.8172; d4 runs along z3 = -y0 (y = -0.1333); alpha4 = +90 turns z4 to -z0, so d5
#   lowers z: 0.1625 - 0.0997 = 0.0628; alpha5 = -90 turns z5 to -y0: y = -(d4 + d6).
# q2 = -90 deg: the upper arm and forearm point up: z = d1 + 0.425 + 0.3922 = 0.9797, and
#   d5 now runs along -x0: x = -0.0997; y unchanged at -0.2329.
# q2 = q4 = -90 deg: the wrist is turned up too, so d5 adds height: z = 0.9797 + 0.0997.
# q1 = +90 deg: the zero pose rotated about the base z: (x, y) -> (-y, x).
HAND_CHECKED = [
    ((0, 0, 0, 0, 0, 0), (-0.8172, -0.2329, 0.0628)),
    ((0, -PI / 2, 0, 0, 0, 0), (-0.0997, -0.2329, 0.9797)),
    ((0, -PI / 2, 0, -PI / 2, 0, 0), (0.0, -0.2329, 1.0794)),
    ((PI / 2, 0, 0, 0, 0, 0), (0.2329, -0.8172, 0.0628)),
]


@pytest.mark.parametrize(("q", "expected"), HAND_CHECKED)
def test_forward_kinematics_matches_hand_checked_poses(q, expected):
    np.testing.assert_allclose(forward_kinematics(np.array(q)), expected, atol=1e-9)


def test_zero_pose_orientation_and_batching():
    # At q = 0 the flange z-axis is -y0 and its x-axis is +x0: roll +90 deg, no pitch/yaw.
    np.testing.assert_allclose(ee_pose(np.zeros(6))[3:], (PI / 2, 0, 0), atol=1e-9)
    q = np.array([h[0] for h in HAND_CHECKED], float)
    np.testing.assert_allclose(forward_kinematics(q), [h[1] for h in HAND_CHECKED], atol=1e-9)
    # A wrist-3 roll spins the tool about its own axis: the flange position is unchanged.
    np.testing.assert_allclose(forward_kinematics([0, 0, 0, 0, 0, 1.0]), HAND_CHECKED[0][1])


def test_tool_offset_moves_along_the_flange_axis():
    # At q = 0 the flange axis is -y0, so a 0.1 m tool lengthens the reach in -y.
    np.testing.assert_allclose(
        forward_kinematics(np.zeros(6), tool_z=0.1), (-0.8172, -0.3329, 0.0628), atol=1e-9
    )


def test_joint_limits_are_the_published_ones():
    assert UR5E.lower[2] == -PI and UR5E.upper[2] == PI  # elbow +-180 deg
    for j in (0, 1, 3, 4, 5):
        assert UR5E.lower[j] == -2 * PI and UR5E.upper[j] == 2 * PI
    assert UR5E.within_limits(np.zeros(6))
    assert not UR5E.within_limits(np.array([0, 0, 3.5, 0, 0, 0]))


def test_workspace_box_contains_hand_checked_poses_and_respects_reach():
    lo, hi = workspace_box(n_samples=20_000)
    for _, p in HAND_CHECKED:
        assert (np.array(p) >= lo).all() and (np.array(p) <= hi).all()
    # No point is further from the shoulder (0, 0, d1) than the sum of the other links.
    reach = 0.425 + 0.3922 + 0.1333 + 0.0997 + 0.0996
    assert (hi[:2] <= reach).all() and (lo[:2] >= -reach).all()
    assert hi[2] <= 0.1625 + reach and lo[2] >= 0.1625 - reach
    # The arm reaches about 0.95 m sideways and above the wrist-up pose; symmetric in x, y.
    assert (hi[:2] > 0.9).all() and (lo[:2] < -0.9).all() and hi[2] > 1.0794
    np.testing.assert_allclose(hi[:2], -lo[:2], atol=0.03)


def test_workspace_box_clipped_to_a_table_top():
    table = ((-0.6, -0.8, 0.0), (0.6, -0.2, 0.4))
    lo, hi = workspace_box(n_samples=5_000, clip_box=table)
    np.testing.assert_allclose(lo, table[0])
    np.testing.assert_allclose(hi, table[1])
    with pytest.raises(ValueError, match="does not overlap"):
        workspace_box(n_samples=1_000, clip_box=((2.0, 2.0, 0.0), (3.0, 3.0, 1.0)))
    with pytest.raises(ValueError, match="clip_box must be"):
        workspace_box(n_samples=1_000, clip_box=((0.5, 0, 0), (0.0, 1, 1)))
