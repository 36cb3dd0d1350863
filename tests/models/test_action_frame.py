"""Actions in the camera's yaw frame (SmallBackboneConfig.action_frame="camera_yaw").

The policy reads the ray slot turned into the frame of the camera it describes and
predicts its chunk in that frame; the camera's azimuth turns the chunk back to the world.
So a camera at an azimuth no training camera had is no new input, the training targets are
the world chunks turned by the true azimuth, and every variant turns by what it knows."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from icwm.envs.psi import SystemConfig
from icwm.geometry import actions_about_z
from icwm.models.ray_estimate import orbit_rays, rays_about_z
from icwm.policy.icwm_policy import ModelPolicy
from icwm.train.batches import ActionTokenCollate
from support.policy_toys import keypoint_obs, tiny_model, tokenizer
from support.synthetic_models import ENV, ray_batch
from support.synthetic_models import tiny_model as synthetic_model

pytestmark = pytest.mark.usefixtures("one_thread")

YAW = dict(ray_estimate=True, ray_estimate_form="camera", action_frame="camera_yaw")
INSTR = "reach the red block"


def test_actions_about_z_turns_the_translation_and_rotation_only():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (3, 5, 7)).astype(np.float32)
    quarter = actions_about_z(a, math.pi / 2)
    np.testing.assert_allclose(quarter[..., [0, 1]], np.stack([-a[..., 1], a[..., 0]], -1),
                               atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(quarter[..., [3, 4]], np.stack([-a[..., 4], a[..., 3]], -1),
                               atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(quarter[..., [2, 5, 6]], a[..., [2, 5, 6]])
    angles = np.array([0.3, -2.0, 1.1])  # one per row
    back = actions_about_z(actions_about_z(a, angles), -angles)
    np.testing.assert_allclose(back, a, atol=1e-6)
    np.testing.assert_allclose(actions_about_z(a, angles)[1], actions_about_z(a[1], -2.0))
    with pytest.raises(ValueError, match=r"\[\.\.\., 7\]"):
        actions_about_z(np.zeros((5, 6)), 0.0)


def test_a_cameras_rays_in_its_yaw_frame_are_those_of_the_camera_at_azimuth_zero():
    points = torch.rand(2, 9, 2) * 2 - 1
    camera = {"azimuth": torch.tensor([2.4, -0.7]), "elevation": torch.tensor([0.6, 0.5]),
              "distance": torch.tensor([1.3, 1.1]), "fovy": torch.tensor([0.8, 0.7])}  # fmt: skip
    turned = rays_about_z(orbit_rays(camera, points, 64, True), -camera["azimuth"])
    at_zero = orbit_rays({**camera, "azimuth": torch.zeros(2)}, points, 64, True)
    torch.testing.assert_close(turned, at_zero, atol=1e-5, rtol=0)


def test_exp_ray_acts_the_same_in_its_cameras_frame_at_every_azimuth():
    """exp_ray turns by the true camera: the same image seen from azimuth 30 and 120 is one
    model input, and the world chunks differ by exactly the quarter turn between them."""
    torch.manual_seed(0)
    model = tiny_model(variant="exp_ray", n_context=0, image_size=24)
    model.cfg = model.cfg.with_small(**YAW)  # the frame is read at run time, not built
    with torch.no_grad():  # large weights, so the chunk is far from zero
        for w in model.parameters():
            w.mul_(8.0)
    policy = ModelPolicy(model, tokenizer())
    obs = keypoint_obs(np.random.default_rng(1))
    chunks = []
    for azimuth in (30.0, 120.0):
        policy.set_system(SystemConfig().with_azimuth(azimuth))
        chunks.append(policy.predict_action(obs, INSTR))
    assert np.abs(chunks[0][:, :2]).max() > 0.05
    np.testing.assert_allclose(chunks[1], actions_about_z(chunks[0], math.pi / 2), atol=1e-5)
    world = tiny_model(variant="exp_ray", n_context=0, image_size=24)  # the world frame:
    policy = ModelPolicy(world, tokenizer())  # the chunks are not a turn of each other
    policy.set_system(SystemConfig().with_azimuth(30.0))
    first = policy.predict_action(obs, INSTR)
    policy.set_system(SystemConfig().with_azimuth(120.0))
    assert not np.allclose(policy.predict_action(obs, INSTR), actions_about_z(first, math.pi / 2))


@pytest.mark.parametrize("variant", ["mv", "icwm"])
def test_estimating_models_report_the_azimuth_they_turn_by(variant):
    """mv and icwm turn by their own estimate: ``generate`` hands its azimuth out, the one
    the estimator gives (icwm's from its clips), and a world-frame model hands none."""
    model = synthetic_model(variant, **YAW)
    b = ENV.batch(4, (30.0, 120.0), np.random.default_rng(0))
    extras: dict = {}
    model.generate(b, extras=extras)
    features = model.obs_encoder.encode(torch.as_tensor(b["query_obs"])).float()
    context = model.encode_context(b) if variant == "icwm" else None
    _, azimuth = model.estimated_view(features, context)
    torch.testing.assert_close(extras["frame_azimuth"], azimuth)
    plain: dict = {}
    synthetic_model(variant, ray_estimate=True, ray_estimate_form="camera").generate(
        b, extras=plain
    )
    assert plain == {}


def test_training_targets_are_the_chunks_turned_by_the_true_azimuth():
    samples = [{"actions": np.full((2, 7), 0.5, np.float32)} for _ in range(2)]
    params = torch.tensor([[math.pi / 2, 0.6, 1.3, 0.8], [0.0, 0.6, 1.3, 0.8]])

    class Record:
        def batch_encode(self, chunks):
            self.chunks = chunks
            return [[1] for _ in chunks]

    tok = Record()
    ActionTokenCollate(lambda s: {"camera_params": params}, tok, yaw_frame=True)(samples)
    np.testing.assert_allclose(tok.chunks[0, 0, :2], [0.5, -0.5], atol=1e-6)  # turned by -90
    np.testing.assert_allclose(tok.chunks[1], samples[1]["actions"])
    with pytest.raises(ValueError, match="camera_params"):
        ActionTokenCollate(lambda s: {}, tok, yaw_frame=True)(samples)
    model = synthetic_model("mv", **YAW)  # a model given raw actions turns them the same way
    b = ray_batch(2, azimuths=(30.0,))
    with pytest.raises(ValueError, match="camera_params"):
        model.loss({k: v for k, v in b.items() if k != "camera_params"})
    turned = model._target_actions(b)
    np.testing.assert_allclose(
        turned,
        actions_about_z(np.asarray(b["actions"]), -b["camera_params"][:, 0].numpy()),
        atol=1e-6,
    )
    assert torch.isfinite(model.loss(b))


def test_the_frame_needs_a_camera_estimate():
    from icwm.models.config import SmallBackboneConfig

    with pytest.raises(ValueError, match="ray_estimate_form='camera'"):
        SmallBackboneConfig(action_frame="camera_yaw")
    with pytest.raises(ValueError, match="ray_estimate_form='camera'"):
        SmallBackboneConfig(action_frame="camera_yaw", ray_estimate=True)
    with pytest.raises(ValueError, match="world, camera_yaw"):
        SmallBackboneConfig(action_frame="base")


def test_served_sessions_turn_each_row_by_its_own_camera():
    """The server's batched forward pass hands each row its own azimuth: batched chunks of
    sessions at three azimuths equal the ones each session computes alone."""
    from icwm.serve.batching import InferCall, predict_batch

    torch.manual_seed(0)
    model = tiny_model(variant="exp_ray", n_context=0, image_size=24)
    model.cfg = model.cfg.with_small(**YAW)
    with torch.no_grad():
        for w in model.parameters():
            w.mul_(8.0)
    base = ModelPolicy(model, tokenizer())
    policies = [base.fork() for _ in range(3)]
    for p, azimuth in zip(policies, (30.0, 120.0, 210.0), strict=True):
        p.set_system(SystemConfig().with_azimuth(azimuth))
    obs = keypoint_obs(np.random.default_rng(1))
    batched = predict_batch([InferCall(p, obs, INSTR, 7, {}) for p in policies])
    alone = [p.predict_action(obs, INSTR) for p in policies]
    assert batched is not None
    for b, a in zip(batched, alone, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-6)
    np.testing.assert_allclose(alone[2], actions_about_z(alone[0], math.pi), atol=1e-5)
