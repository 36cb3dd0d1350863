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
    assert math.isnan(float(policy._clips_azimuth(index)))


def test_each_step_row_carries_the_clips_azimuth_for_the_server_to_batch():
    from support.synthetic_models import ENV

    model = tiny_model("icwm", ray_estimate=True, ray_estimate_form="camera")
    policy = ModelPolicy(model, TOKENIZER, ray_source="clips_geometry", tcp_detector=_detector(),
                         ablation="no_context")  # fmt: skip
    obs = {"keypoints": np.zeros((ENV.n_keypoints, 2), np.float32)}
    row, _ = policy.step_inputs(obs, "reach the red block")
    assert row["camera_azimuth"].shape == (1,) and math.isnan(float(row["camera_azimuth"]))
    assert policy.predict_action(obs, "reach the red block").shape[1] == 7
    plain, _ = ModelPolicy(model, TOKENIZER, ablation="no_context").step_inputs(obs, "reach")
    assert "camera_azimuth" not in plain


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
