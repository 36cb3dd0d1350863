"""The clips' geometry (icwm.models.clip_geometry): the azimuth and elevation that explain
the TCP's image motion under the clips' commands, at views no training camera had; the
TCP detector's save / load; the model's azimuth override of its camera estimate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from icwm.envs.camera import project
from icwm.envs.psi import CameraConfig
from icwm.models.clip_geometry import (
    DistanceCalibration,
    OrbitView,
    TcpDetector,
    clip_misses,
    fit_distance_calibration,
    orbit_view_from_clips,
)
from icwm.models.ray_estimate import decode_camera, orbit_rays
from support.synthetic_models import tiny_model

pytestmark = pytest.mark.usefixtures("one_thread")


def _clips(camera: CameraConfig, n: int, rng: np.random.Generator, noise_px: float = 0.0):
    """n clips of a TCP near the table centre moved by commands u (metres here; any positive
    gain is the same camera): start point, image motion, command, each [1, n, ...]."""
    p0 = rng.uniform([-0.15, -0.15, 0.05], [0.15, 0.15, 0.3], (n, 3))
    u = rng.uniform(-0.05, 0.05, (n, 3))
    s, e = project(camera, p0), project(camera, p0 + u)
    e = e + rng.normal(0, noise_px / 32, e.shape)  # 64 px images: 32 px per unit
    t = lambda a: torch.tensor(a, dtype=torch.float32)[None]  # noqa: E731
    return t(s), t(e - s), t(u)


@pytest.mark.parametrize("azimuth", [135.0, 225.0, 200.0, 10.0, 300.0])
@pytest.mark.parametrize("elevation", [20.0, 35.0, 50.0])
def test_the_clips_name_the_camera_where_no_training_camera_was(azimuth, elevation):
    camera = CameraConfig(azimuth_deg=azimuth, elevation_deg=elevation)
    start, motion, moves = _clips(camera, 5, np.random.default_rng(int(azimuth + elevation)))
    az, el, _ = orbit_view_from_clips(
        start, motion, moves, torch.ones(1, 5, dtype=torch.bool),
        torch.full((1,), math.radians(camera.fovy_deg)),
    )  # fmt: skip
    # not exact: one scale serves every clip, whose depths differ by up to ~15 %
    az_err = (math.degrees(float(az)) - azimuth + 180) % 360 - 180
    assert abs(az_err) <= 4.0, (azimuth, elevation, az_err)
    # elevation is read off the vertical motion only, and less well (the policy uses the
    # azimuth alone)
    assert abs(math.degrees(float(el)) - elevation) <= 6.0


def test_noisy_points_give_an_unbiased_estimate():
    """Half a pixel of noise on ~3 px motions: spread, no lean toward any value."""
    rng = np.random.default_rng(0)
    camera = CameraConfig(azimuth_deg=135.0)
    errs = []
    for _ in range(60):
        start, motion, moves = _clips(camera, 5, rng, noise_px=0.5)
        az, _, _ = orbit_view_from_clips(
            start, motion, moves, torch.ones(1, 5, dtype=torch.bool),
            torch.full((1,), math.radians(45.0)),
        )  # fmt: skip
        errs.append((math.degrees(float(az)) - 135.0 + 180) % 360 - 180)
    assert abs(float(np.median(errs))) < 3.0
    assert float(np.mean(np.abs(errs))) < 12.0


def test_a_row_without_clips_gets_nan_and_the_others_their_own():
    rng = np.random.default_rng(1)
    rows = [_clips(CameraConfig(azimuth_deg=a), 4, rng) for a in (60.0, 240.0)]
    start, motion, moves = (torch.cat(parts) for parts in zip(*rows, strict=True))
    valid = torch.tensor([[True] * 4, [False] * 4])
    az, el, _ = orbit_view_from_clips(start, motion, moves, valid, torch.full((2,), 0.785))
    assert abs(math.degrees(float(az[0])) - 60.0) <= 4.0
    assert math.isnan(float(az[1])) and math.isnan(float(el[1]))


def _read(cameras: list[CameraConfig], rng: np.random.Generator, n: int = 20) -> OrbitView:
    rows = [_clips(c, n, rng) for c in cameras]
    start, motion, moves = (torch.cat(parts) for parts in zip(*rows, strict=True))
    fovy = torch.tensor([math.radians(c.fovy_deg) for c in cameras])
    return orbit_view_from_clips(
        start, motion, moves, torch.ones(len(cameras), n, dtype=bool), fovy
    )


def test_the_distance_calibration_names_distances_outside_the_trained_range():
    """Fit on the benchmark's training settings (1.18-1.42 m, fov 41-49, elevation 28-42),
    read at 1.0 and 1.6 m: the motion scale extrapolates where a regressor would not."""
    rng = np.random.default_rng(0)
    settings = [(35, 1.30, 45), (28, 1.18, 41), (42, 1.42, 49), (28, 1.42, 45), (42, 1.18, 45)]
    train = [
        CameraConfig(azimuth_deg=a, elevation_deg=e, distance=d, fovy_deg=f)
        for a in (30.0, 120.0, 240.0, 300.0) for e, d, f in settings for _ in range(3)
    ]  # fmt: skip
    fovy = torch.tensor([math.radians(c.fovy_deg) for c in train])
    cal = fit_distance_calibration(
        _read(train, rng), fovy, torch.tensor([c.distance for c in train])
    )
    assert cal.gain > 0
    for distance in (1.0, 1.6):
        test = [CameraConfig(azimuth_deg=a, distance=distance) for a in (60.0, 135.0, 225.0)]
        view = _read(test, rng)
        reach, offset = cal.terms(view)
        read = reach / math.tan(math.radians(45.0) / 2) + offset
        assert (read - distance).abs().max() < 0.08, (distance, read)
    with pytest.raises(ValueError, match="at least 2"):
        nothing = OrbitView(*(torch.full((3,), math.nan) for _ in range(3)))
        fit_distance_calibration(nothing, fovy[:3], torch.ones(3))


def test_the_detector_saves_and_loads_the_same_function(tmp_path):
    torch.manual_seed(0)
    detector = TcpDetector(image_size=16, conv_channels=(4, 4), spatial_keypoints=4, hidden=8)
    images = torch.randint(0, 255, (3, 3, 16, 16), dtype=torch.uint8)
    detector.save(tmp_path / "det", {"note": "test"})
    loaded = TcpDetector.load(tmp_path / "det")
    torch.testing.assert_close(loaded.points(images), detector.eval().points(images))
    assert loaded.distance_calibration is None  # saved without one
    detector.distance_calibration = DistanceCalibration(gain=0.04, height=0.3)
    detector.save(tmp_path / "det", {"note": "test"})
    assert TcpDetector.load(tmp_path / "det").distance_calibration == DistanceCalibration(0.04, 0.3)
    with pytest.raises(FileNotFoundError, match="icwm train tcp-detector"):
        TcpDetector.load(tmp_path / "nothing")


def test_the_clips_camera_replaces_only_the_parts_it_carries():
    """Row 0 carries azimuth, elevation and the distance terms, row 1 only NaN: row 0's rays
    are an orbit camera's with those parts (the distance through the estimate's own fovy),
    row 1 keeps the estimate."""
    model = tiny_model("icwm", ray_estimate=True, ray_estimate_form="camera")
    k = model.obs_encoder.n_points
    features = torch.rand(2, model.obs_encoder.feature_dim) * 2 - 1
    plain = model.estimate_rays(features, None)
    given = torch.tensor([[math.radians(135.0), math.radians(50.0), 0.5, 0.2], [math.nan] * 4])
    moved = model.estimate_rays(features, None, given)
    torch.testing.assert_close(moved[1], plain[1])  # NaN: the estimate's own
    camera = decode_camera(model.ray_estimator.raw(features))
    camera["azimuth"] = given[:, 0].nan_to_num(0.0)
    camera["elevation"] = given[:, 1].nan_to_num(0.0)
    camera["distance"] = 0.5 / torch.tan(camera["fovy"] / 2) + 0.2
    points = features[:, : 2 * k].reshape(2, k, 2)
    est = model.ray_estimator
    want = orbit_rays(camera, points, est.image_size, est.align_corners)
    torch.testing.assert_close(moved[0], want[0])
    assert not torch.allclose(moved[0], plain[0])
    azimuth_only = given.clone()
    azimuth_only[0, 1:] = math.nan
    camera = decode_camera(model.ray_estimator.raw(features))
    camera["azimuth"] = given[:, 0].nan_to_num(0.0)
    want = orbit_rays(camera, points, est.image_size, est.align_corners)
    torch.testing.assert_close(model.estimate_rays(features, None, azimuth_only)[0], want[0])


def test_a_rays_form_estimate_refuses_a_clips_camera():
    model = tiny_model("icwm", ray_estimate=True, ray_estimate_form="rays")
    features = torch.rand(1, model.obs_encoder.feature_dim)
    with pytest.raises(ValueError, match="ray_estimate_form='camera'"):
        model.estimate_rays(features, None, torch.zeros(1, 4))


def _read_clips(start, motion, moves, factor=0.0, valid=None):
    n = start.shape[1]
    valid = torch.ones(1, n, dtype=torch.bool) if valid is None else valid
    fovy = torch.full((1,), math.radians(45.0))
    return orbit_view_from_clips(start, motion, moves, valid, fovy, outlier_factor=factor)


def _az_err(view: OrbitView, truth: float) -> float:
    return abs((math.degrees(float(view.azimuth)) - truth + 180) % 360 - 180)


def test_a_second_reading_leaves_out_the_clips_a_lost_detector_put_pixels_off():
    """20 clips at 0.3 px noise, 3 of them 6 px off (a detector far from its frames):
    least squares follows the three; read again without them, the answer comes back."""
    rng = np.random.default_rng(4)
    camera = CameraConfig(azimuth_deg=240.0, distance=1.0)
    plain_errs, robust_errs = [], []
    for _ in range(20):
        start, motion, moves = _clips(camera, 20, rng, noise_px=0.3)
        bad = torch.as_tensor(rng.choice(20, 3, replace=False))
        angle = torch.as_tensor(rng.uniform(0, 2 * math.pi, 3), dtype=torch.float32)
        motion[0, bad] += 6 / 32 * torch.stack([angle.cos(), angle.sin()], -1)
        plain_errs.append(_az_err(_read_clips(start, motion, moves), 240.0))
        robust_errs.append(_az_err(_read_clips(start, motion, moves, 3.0), 240.0))
    assert np.mean(robust_errs) < 2.5 < np.mean(plain_errs), (robust_errs, plain_errs)


def test_without_outliers_the_second_reading_keeps_every_clip():
    rng = np.random.default_rng(5)
    camera = CameraConfig(azimuth_deg=135.0, elevation_deg=42.0)
    start, motion, moves = _clips(camera, 20, rng, noise_px=0.3)
    misses = clip_misses(_read_clips(start, motion, moves), start, motion, moves,
                         torch.full((1,), math.radians(45.0)))  # fmt: skip
    assert misses.shape == (1, 20) and (misses <= 3 * misses.median()).all()
    for a, b in zip(
        _read_clips(start, motion, moves), _read_clips(start, motion, moves, 3.0), strict=True
    ):
        torch.testing.assert_close(a, b)


def test_the_second_reading_keeps_rows_without_clips_nan():
    rng = np.random.default_rng(6)
    one = _clips(CameraConfig(azimuth_deg=60.0), 6, rng, noise_px=0.3)
    start, motion, moves = (torch.cat([t, t]) for t in one)
    valid = torch.tensor([[True] * 6, [False] * 6])
    view = _read_clips(start, motion, moves, 3.0, valid)
    assert torch.isfinite(view.azimuth[0]) and view.azimuth[1].isnan()
    alone = _read_clips(*one, 3.0)  # the row with clips reads as it would alone
    for a, b in zip(alone, view, strict=True):
        torch.testing.assert_close(a, b[:1])
