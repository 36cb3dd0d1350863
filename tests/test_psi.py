import math

import pytest

from icwm.envs.psi import (
    HELDOUT_AZIMUTHS,
    TRAIN_AZIMUTHS,
    CameraConfig,
    SystemConfig,
    camera_rig,
    resolve_azimuths,
)


def test_protocol_splits_are_the_papers():
    assert TRAIN_AZIMUTHS == (30, 60, 90, 120, 240, 270, 300, 330)
    assert HELDOUT_AZIMUTHS == (45, 135, 225, 255, 285, 315)
    assert len(resolve_azimuths("all")) == 14
    assert not set(TRAIN_AZIMUTHS) & set(HELDOUT_AZIMUTHS)


def test_resolve_custom_list_and_bad_name():
    assert resolve_azimuths("45, 0, 359.5") == (45.0, 0.0, 359.5)
    for bad in ("45, 400", "999", "-30", "360"):  # not wrapped: 999 is a typo, not 279
        with pytest.raises(ValueError, match=r"must be in \[0, 360\)"):
            resolve_azimuths(bad)
    with pytest.raises(ValueError, match="empty azimuth list"):
        resolve_azimuths(" , ")
    with pytest.raises(ValueError, match="heldout"):
        resolve_azimuths("unseen")


def test_roundtrip_and_rotation():
    psi = SystemConfig().with_azimuth(45)
    assert SystemConfig.from_dict(psi.to_dict()) == psi
    assert psi.rotated(180).camera.azimuth_deg == 225.0
    assert psi.rotated(180).key != psi.key
    with pytest.raises(ValueError, match="SystemConfig"):
        SystemConfig.from_dict({"camera": {}})


def test_camera_position_on_orbit():
    cam = CameraConfig(azimuth_deg=90, elevation_deg=0, distance=2.0, lookat=(0.1, 0, 0.5))
    x, y, z = cam.position()
    assert math.isclose(x, 0.1, abs_tol=1e-9) and math.isclose(y, 2.0) and math.isclose(z, 0.5)
    with pytest.raises(ValueError, match="elevation"):
        CameraConfig(elevation_deg=95)


def test_camera_rig():
    rig = camera_rig("train")
    assert [p.camera.azimuth_deg for p in rig] == list(TRAIN_AZIMUTHS)
