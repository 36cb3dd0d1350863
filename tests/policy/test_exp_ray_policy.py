"""The EXP-ray policy builds the ray map of the env's true camera for every psi it is told
(azimuth and the configurations beyond it: elevation, distance, field of view)."""

import dataclasses

import numpy as np
import pytest
import torch

from icwm.envs.psi import CameraConfig, SystemConfig
from icwm.envs.raymap import ray_map
from icwm.policy.icwm_policy import ModelPolicy
from support.policy_toys import keypoint_obs, tiny_model, tokenizer

INSTR = "put the red block on the plate"
PSIS = [
    SystemConfig(),
    SystemConfig().with_azimuth(225.0),
    SystemConfig(camera=CameraConfig(elevation_deg=55.0)),
    SystemConfig(camera=CameraConfig(distance=1.0)),
    SystemConfig(camera=CameraConfig(fovy_deg=60.0)),
]


def test_each_psi_gives_its_own_ray_map_and_no_camera_words():
    model = tiny_model(variant="exp_ray", n_context=0, image_size=24)
    policy = ModelPolicy(model, tokenizer())
    assert not policy.uses_context
    with pytest.raises(ValueError, match="set_system"):
        policy.predict_action(keypoint_obs(np.random.default_rng(0)), INSTR)
    seen = []
    real = model.generate

    def spy(batch, **kw):
        seen.append(batch)
        return real(batch, **kw)

    model.generate = spy
    outs = []
    for psi in PSIS:
        policy.set_system(psi)
        outs.append(policy.predict_action(keypoint_obs(np.random.default_rng(0)), INSTR))
        rays = seen[-1]["ray_map"]
        assert rays.shape == (1, 6, 24, 24)
        np.testing.assert_array_equal(rays[0].numpy(), ray_map(psi.camera, 24))
        assert model.instruction_texts(seen[-1]) == [INSTR]
    # the same observation under another camera is another model input
    tokens = [model.query_tokens(b)[0] for b in seen]
    for i in range(1, len(tokens)):
        assert not torch.allclose(tokens[0], tokens[i])
    assert all(o.shape == (5, 7) for o in outs)


def test_other_variants_do_not_build_a_map():
    policy = ModelPolicy(tiny_model(variant="exp", n_context=0), tokenizer())
    policy.set_system(dataclasses.replace(SystemConfig()))
    assert policy.ray_map is None


def test_served_exp_ray_sessions_batch_with_their_own_ray_maps():
    """The server's batching builds each row as predict_action does (query_batch), so an
    EXP-ray row carries its session's ray map: batched chunks equal the ones alone."""
    from icwm.serve.batching import InferCall, predict_batch

    torch.manual_seed(0)
    model = tiny_model(variant="exp_ray", n_context=0, image_size=24)
    with torch.no_grad():  # large weights, so the camera visibly moves the chunk
        for w in model.parameters():
            w.mul_(8.0)
    base = ModelPolicy(model, tokenizer())
    policies = [base.fork() for _ in PSIS]
    for p, psi in zip(policies, PSIS, strict=True):
        p.set_system(psi)
    obs = keypoint_obs(np.random.default_rng(1))
    calls = [InferCall(p, obs, INSTR, 7, {}) for p in policies]
    seen = []
    real = model.generate

    def spy(batch, **kw):
        seen.append(batch)
        return real(batch, **kw)

    model.generate = spy
    batched = predict_batch(calls)
    assert batched is not None and len(seen) == 1 and seen[0]["ray_map"].shape[0] == len(PSIS)
    alone = [p.predict_action(obs, INSTR) for p in policies]
    for b, a in zip(batched, alone, strict=True):
        np.testing.assert_array_equal(b, a)
