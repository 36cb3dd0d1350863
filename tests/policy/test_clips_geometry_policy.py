"""ray_source="clips_geometry": only an icwm policy with a camera estimate and a TCP
detector may use it; without clips it keeps the estimate; evaluation checks the pair; the
detector trains on demo and probe frames alike (icwm.train.tcp_detector)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import camera_rig
from icwm.errors import UserError
from icwm.eval.config import EvalConfig
from icwm.models.clip_geometry import TcpDetector
from icwm.policy.icwm_policy import ModelPolicy
from icwm.train.tcp_detector import TcpDetectorConfig, train_tcp_detector
from icwm.types import ClipPool
from support.synthetic_models import TOKENIZER, tiny_model

pytestmark = pytest.mark.usefixtures("one_thread")


def _detector():
    return TcpDetector(image_size=16, conv_channels=(4, 4), spatial_keypoints=4, hidden=8)


def test_only_an_icwm_camera_estimate_with_a_detector_may_read_the_clips_geometry():
    camera = dict(ray_estimate=True, ray_estimate_form="camera")
    with pytest.raises(UserError, match="icwm checkpoint"):
        ModelPolicy(tiny_model("mv", **camera), TOKENIZER, ray_source="clips_geometry",
                    tcp_detector=_detector())  # fmt: skip
    with pytest.raises(UserError, match="form 'rays'"):
        ModelPolicy(tiny_model("icwm", ray_estimate=True, ray_estimate_form="rays"), TOKENIZER,
                    ray_source="clips_geometry", tcp_detector=_detector())  # fmt: skip
    with pytest.raises(UserError, match="needs a TCP detector"):
        ModelPolicy(tiny_model("icwm", **camera), TOKENIZER, ray_source="clips_geometry")
    with pytest.raises(ValueError, match="only with ray_source='clips_geometry'"):
        ModelPolicy(tiny_model("icwm", **camera), TOKENIZER, tcp_detector=_detector())


def test_without_clips_the_estimate_keeps_its_own_azimuth():
    model = tiny_model("icwm", ray_estimate=True, ray_estimate_form="camera")
    policy = ModelPolicy(model, TOKENIZER, ray_source="clips_geometry", tcp_detector=_detector(),
                         ablation="no_context")  # fmt: skip
    _, index = policy._drawn_context({})
    assert policy._clips_camera(index).isnan().all()


def test_each_step_row_carries_the_clips_azimuth_for_the_server_to_batch():
    from support.synthetic_models import ENV

    model = tiny_model("icwm", ray_estimate=True, ray_estimate_form="camera")
    policy = ModelPolicy(model, TOKENIZER, ray_source="clips_geometry", tcp_detector=_detector(),
                         ablation="no_context")  # fmt: skip
    obs = {"keypoints": np.zeros((ENV.n_keypoints, 2), np.float32)}
    row, _ = policy.step_inputs(obs, "reach the red block")
    assert row["clips_camera"].shape == (1, 4) and row["clips_camera"].isnan().all()
    assert policy.predict_action(obs, "reach the red block").shape[1] == 7
    plain, _ = ModelPolicy(model, TOKENIZER, ablation="no_context").step_inputs(obs, "reach")
    assert "clips_camera" not in plain


def test_evaluation_needs_the_source_and_the_detector_together():
    with pytest.raises(UserError, match="go together"):
        EvalConfig(checkpoint="x", ray_source="clips_geometry")
    with pytest.raises(UserError, match="go together"):
        EvalConfig(checkpoint="x", tcp_detector="runs/x/tcp_detector")


def test_the_detector_trains_on_demo_and_probe_frames(tmp_path):
    """16 px frames whose TCP (keypoint 0) is the one bright pixel."""
    store = EpisodeStore(tmp_path / "ds", create=True)
    rng = np.random.default_rng(0)

    def frames(n):
        pix = rng.integers(0, 16, (n, 2))
        img = np.zeros((n, 16, 16, 3), np.uint8)
        img[np.arange(n), pix[:, 1], pix[:, 0]] = 255
        kp = np.repeat((pix / 7.5 - 1.0)[:, None], 2, axis=1).astype(np.float32)  # [n, 2, 2]
        return img, kp

    rig = camera_rig((30.0,))
    for e in range(3):
        ep = Episode(
            episode_id=f"reach-s{e:05d}", states=np.zeros((4, 4)),
            actions=np.zeros((4, 7), np.float32), proprio=np.zeros((4, 8), np.float32),
            task="reach", instruction="reach", success=True, seed=e,
        )  # fmt: skip
        store.write_episode(ep)
        img, kp = frames(4)
        store.write_view(ep.episode_id, rig[0].to_dict(), rig[0].key, img, kp)
    (s_img, s_kp), (e_img, e_kp) = frames(10), frames(10)
    actions = np.zeros((10, 2, 7), np.float32)
    pools = {
        "rgb": ClipPool(start_obs=s_img, actions=actions, end_obs=e_img, psi=rig[0].to_dict()),
        "keypoints": ClipPool(start_obs=s_kp, actions=actions, end_obs=e_kp, psi=rig[0].to_dict()),
    }
    store.write_probes("random", rig[0].key, pools)
    out = train_tcp_detector(TcpDetectorConfig(
        dataset=str(store.root), out=str(tmp_path / "det"), views="stored", image_size=16,
        conv_channels=(4, 4), spatial_keypoints=4, hidden=8, steps=3, batch_size=4,
    ))  # fmt: skip
    import json

    meta = json.loads((out / "tcp_detector.json").read_text())
    assert (meta["demo_frames"], meta["probe_frames"]) == (12, 20)
    points = TcpDetector.load(out).points(torch.from_numpy(np.moveaxis(s_img, -1, 1).copy()))
    assert points.shape == (10, 2) and torch.isfinite(points).all()


def _geometry_policy(
    reads: str, clips: str, calibrated: bool = True, outliers: float = 0.0
) -> ModelPolicy:
    """A policy whose pool holds 12 clips of a TCP seen by a camera at azimuth 135,
    elevation 50, 1.0 m (set as the detector's points would be, without images)."""

    from icwm.envs.camera import project
    from icwm.envs.psi import CameraConfig
    from icwm.models.clip_geometry import DistanceCalibration

    detector = _detector()
    if calibrated:
        detector.distance_calibration = DistanceCalibration(gain=1.0, height=0.0)
    model = tiny_model("icwm", ray_estimate=True, ray_estimate_form="camera")
    policy = ModelPolicy(model, TOKENIZER, ray_source="clips_geometry", tcp_detector=detector,
                         geometry_reads=reads, geometry_clips=clips,
                         geometry_outliers=outliers)  # fmt: skip
    rng = np.random.default_rng(0)
    camera = CameraConfig(azimuth_deg=135.0, elevation_deg=50.0, distance=1.0)
    assert math.isclose(camera.fovy_deg, 45.0)  # the nominal fov the policy assumes
    p0 = rng.uniform([-0.1, -0.1, 0.1], [0.1, 0.1, 0.2], (12, 3))
    u = rng.uniform(-0.05, 0.05, (12, 3))
    start, end = project(camera, p0), project(camera, p0 + u)
    as_t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    policy.clips_camera.tcp = (as_t(start), as_t(end - start), as_t(u))
    return policy


@pytest.mark.parametrize(
    "reads, filled", [("azimuth", [0]), ("view", [0, 1]), ("camera", [0, 1, 2, 3])]
)
def test_the_clips_camera_carries_what_geometry_reads_names(reads, filled):
    row = _geometry_policy(reads, "pool")._clips_camera(torch.arange(3))[0]
    assert [i for i in range(4) if not row[i].isnan()] == filled
    assert abs(float(torch.rad2deg(row[0])) - 135.0) <= 3.0
    if reads != "azimuth":
        assert abs(float(torch.rad2deg(row[1])) - 50.0) <= 6.0
    if reads == "camera":  # gain 1 (commands in metres), height 0: the TCP's own depth
        depth = float(row[2]) / math.tan(math.radians(22.5)) + float(row[3])
        assert 0.8 < depth < 1.1, depth  # the camera 1.0 m from the look-at, TCP above it


def test_pool_reads_every_clip_and_drawn_only_the_steps_clips():
    from icwm.models.clip_geometry import orbit_view_from_clips

    drawn, pool = _geometry_policy("view", "drawn"), _geometry_policy("view", "pool")
    index = torch.tensor([0, 1])
    start, motion, moves = (t[None] for t in pool.clips_camera.tcp)
    every = orbit_view_from_clips(
        start, motion, moves, torch.ones(1, 12, dtype=torch.bool), torch.full((1,), 0.785)
    )
    two = orbit_view_from_clips(
        start[:, index], motion[:, index], moves[:, index], torch.ones(1, 2, dtype=torch.bool),
        torch.full((1,), 0.785),
    )  # fmt: skip
    torch.testing.assert_close(pool._clips_camera(index)[0, :2], torch.stack(every[:2])[:, 0])
    torch.testing.assert_close(drawn._clips_camera(index)[0, :2], torch.stack(two[:2])[:, 0])
    assert pool._clips_camera(None).isnan().all()  # no clips drawn (no_context): nothing


def test_reading_the_distance_needs_a_calibrated_detector():
    with pytest.raises(UserError, match="distance calibration"):
        _geometry_policy("camera", "pool", calibrated=False)
    with pytest.raises(ValueError, match="geometry_reads"):
        _geometry_policy("everything", "pool")
    with pytest.raises(UserError, match="need ray_source='clips_geometry'"):
        EvalConfig(checkpoint="x", geometry_clips="pool")


def test_the_outlier_factor_reaches_the_pools_reading():
    from icwm.models.clip_geometry import orbit_view_from_clips

    plain, robust = _geometry_policy("view", "pool"), _geometry_policy("view", "pool", outliers=3)
    assert robust.metadata()["geometry_outliers"] == 3.0
    for policy in (plain, robust):  # two clips a lost detector put 8 px off
        start, motion, moves = policy.clips_camera.tcp
        motion[:2] += 8 / 32
    start, motion, moves = (t[None] for t in robust.clips_camera.tcp)
    every, fovy = torch.ones(1, 12, dtype=torch.bool), torch.full((1,), math.radians(45.0))
    want = orbit_view_from_clips(start, motion, moves, every, fovy, outlier_factor=3.0)
    got = robust._clips_camera(torch.arange(3))[0, :2]
    torch.testing.assert_close(got, torch.stack(want[:2])[:, 0])
    assert not torch.allclose(got, plain._clips_camera(torch.arange(3))[0, :2])
    with pytest.raises(ValueError, match="geometry_outliers"):
        _geometry_policy("view", "pool", outliers=-1)
    with pytest.raises(UserError, match="geometry_outliers"):
        EvalConfig(checkpoint="x", geometry_outliers=3.0)
