"""Orbit and image-convention math of the LIBERO camera (pure numpy: runs without LIBERO)."""

import math

import numpy as np
import pytest

from icwm.envs.libero import camera as cl
from icwm.envs.psi import HELDOUT_AZIMUTHS, TRAIN_AZIMUTHS, CameraConfig
from icwm.geometry import quat_from_rot, rot_from_quat, rot_from_rotvec

# LIBERO's kitchen-table agentview and its scene centre.
BASE_POS = np.array([0.6586, 0.0, 1.6104])
BASE_QUAT = np.array([0.6380, 0.3048, 0.3048, 0.6380])
PIVOT = np.array([0.0, 0.0, 0.9])


def test_default_psi_is_liberos_own_camera():
    pos, quat = cl.orbit_pose(BASE_POS, BASE_QUAT, PIVOT, CameraConfig(azimuth_deg=0.0))
    np.testing.assert_allclose(pos, BASE_POS, atol=1e-9)
    np.testing.assert_allclose(rot_from_quat(quat), rot_from_quat(BASE_QUAT), atol=1e-9)


@pytest.mark.parametrize("az", TRAIN_AZIMUTHS + HELDOUT_AZIMUTHS)
def test_azimuth_rotates_position_and_orientation_about_world_z(az):
    pos, quat = cl.orbit_pose(BASE_POS, BASE_QUAT, PIVOT, CameraConfig(azimuth_deg=az))
    a0, e0, d0 = cl.spherical(BASE_POS, PIVOT)
    a1, e1, d1 = cl.spherical(pos, PIVOT)
    assert (a1 - a0) % 360 == pytest.approx(az % 360, abs=1e-6)
    assert (e1, d1) == pytest.approx((e0, d0), abs=1e-9)
    rz = rot_from_rotvec([0, 0, math.radians(az)])
    np.testing.assert_allclose(rot_from_quat(quat), rz @ rot_from_quat(BASE_QUAT), atol=1e-9)


@pytest.mark.parametrize("convention", list(cl.IMAGE_CONVENTIONS))
def test_a_point_on_the_rotation_axis_stays_put_in_the_image(convention):
    """Rigid rotation about z through the pivot: the pivot's image position is invariant,
    and a point off the axis moves."""
    pts = np.array([PIVOT, PIVOT + [0.2, 0.1, 0.0]])
    uv = []
    for az in (0.0, 45.0, 120.0):
        pos, quat = cl.orbit_pose(BASE_POS, BASE_QUAT, PIVOT, CameraConfig(azimuth_deg=az))
        uv.append(cl.project(pos, quat, 45.0, pts, convention))
    np.testing.assert_allclose(uv[0][0], uv[1][0], atol=1e-9)
    np.testing.assert_allclose(uv[0][0], uv[2][0], atol=1e-9)
    assert np.linalg.norm(uv[0][1] - uv[1][1]) > 0.05


def test_elevation_and_distance_about_the_pivot():
    cam = CameraConfig(azimuth_deg=0.0, elevation_deg=45.0, distance=1.3 * 1.5)
    pos, _ = cl.orbit_pose(BASE_POS, BASE_QUAT, PIVOT, cam)
    _, e0, d0 = cl.spherical(BASE_POS, PIVOT)
    _, e1, d1 = cl.spherical(pos, PIVOT)
    assert e1 == pytest.approx(e0 + 10.0, abs=1e-6)
    assert d1 == pytest.approx(1.5 * d0, abs=1e-9)


def test_projection_matches_the_image_conventions():
    """The pixel a point projects to under each convention is where apply_convention
    moves the raw pixel: checked on a synthetic raw image with one lit pixel."""
    size = 33
    pos, quat = cl.orbit_pose(BASE_POS, BASE_QUAT, PIVOT, CameraConfig(azimuth_deg=30.0))
    point = PIVOT + np.array([0.1, 0.15, 0.05])
    u, v = cl.project(pos, quat, 45.0, point, "raw")
    raw = np.zeros((size, size, 3), np.uint8)
    col, row = round((u + 1) * size / 2 - 0.5), round((v + 1) * size / 2 - 0.5)
    raw[row, col] = 255
    for conv in cl.IMAGE_CONVENTIONS:
        img = cl.apply_convention(raw, conv)
        uc, vc = cl.project(pos, quat, 45.0, point, conv)
        c2, r2 = round((uc + 1) * size / 2 - 0.5), round((vc + 1) * size / 2 - 0.5)
        assert img[r2, c2, 0] == 255, conv


def test_quaternion_round_trip_and_bad_convention():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(quat_from_rot(rot_from_quat(q)), q, atol=1e-9)
    with pytest.raises(ValueError, match="valid"):
        cl.apply_convention(np.zeros((4, 4, 3), np.uint8), "flipped")
