"""Estimated rays (SmallBackboneConfig.ray_estimate): mv, exp and icwm predict the query
camera's per-keypoint rays and read the prediction where exp_ray reads the true ones. The
true ray map is a training target only: it never changes a prediction, it is required by
the loss, icwm's estimate reads its clips and mv's cannot, and the estimator learns it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from icwm.envs.raymap import ray_map
from icwm.train.batches import RayMapCollate
from icwm.train.checkpoint import load_model
from icwm.train.commands import run_training
from support.context_checks import assert_pool_selection_equals_direct, only_clips
from support.synthetic_models import ENV, ray_batch, tiny_model
from support.tiny_real import tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


def _model(variant: str, **small):
    return tiny_model(variant, **{"ray_estimate": True, **small})


def _batch(n: int = 4, seed: int = 0, azimuths=(30.0, 120.0)) -> dict:
    return ray_batch(n, seed, azimuths)


def test_every_variant_but_exp_ray_builds_the_same_estimator():
    counts = {v: sum(p.numel() for p in _model(v).parameters()) for v in ("mv", "exp", "icwm")}
    assert len(set(counts.values())) == 1, counts
    ray = _model("exp_ray")
    assert ray.ray_estimator is None  # it reads the true map
    assert (
        ray.obs_encoder.to_tokens[0].in_features
        == _model("mv").obs_encoder.to_tokens[0].in_features
    )  # the same observation MLP either way
    plain = sum(p.numel() for p in _model("icwm", ray_estimate=False).parameters())
    assert counts["icwm"] > plain


@pytest.mark.parametrize("variant", ["mv", "icwm"])
def test_the_true_map_never_changes_a_prediction(variant):
    model, b = _model(variant), _batch()
    ref = model(b)[0]
    rolled = {**b, "ray_map": torch.roll(b["ray_map"], 1, dims=0)}
    torch.testing.assert_close(model(rolled)[0], ref)
    torch.testing.assert_close(model({k: v for k, v in b.items() if k != "ray_map"})[0], ref)
    without = {k: v for k, v in b.items() if k != "ray_map"}
    assert model.generate(without) == model.generate(b)


def test_loss_adds_the_weighted_ray_error_and_needs_the_map():
    b = _batch()
    with_aux, no_aux = _model("icwm"), _model("icwm", ray_estimate_weight=0.0)
    extras: dict = {}
    with_aux(b, extras=extras)
    torch.testing.assert_close(with_aux.loss(b) - no_aux.loss(b), extras["ray_loss"])
    assert extras["ray_loss"] > 0
    with pytest.raises(ValueError, match="ray_map"):
        with_aux.loss({k: v for k, v in b.items() if k != "ray_map"})
    plain = _model("icwm", ray_estimate=False)
    assert torch.isfinite(plain.loss({k: v for k, v in b.items() if k != "ray_map"}))


def test_icwm_estimates_from_its_clips_mv_cannot():
    icwm, mv = _model("icwm"), _model("mv")
    b = _batch()
    features = icwm.obs_encoder.encode(torch.as_tensor(b["query_obs"])).float()
    cache = icwm.encode_context(b)
    est = icwm.estimate_rays(features, cache)
    moved = dataclasses.replace(cache, clip_moves=-cache.clip_moves)
    assert not torch.allclose(est, icwm.estimate_rays(features, moved))
    # no valid clip pools to zeros: the estimate from the query alone
    none = dataclasses.replace(cache, clip_valid=torch.zeros_like(cache.clip_valid))
    torch.testing.assert_close(
        icwm.estimate_rays(features, none), icwm.estimate_rays(features, None)
    )
    flipped = dict(b, context_actions=-torch.as_tensor(b["context_actions"]))
    torch.testing.assert_close(mv(b)[0], mv(flipped)[0])


def test_pool_selection_and_zero_clips():
    icwm = _model("icwm")
    b = _batch(1, seed=3, azimuths=(60.0,))
    assert_pool_selection_equals_direct(icwm, b, [2, 0])
    empty = only_clips(b, slice(0, 0))
    assert torch.isfinite(icwm(empty)[0]).all() and len(icwm.generate(empty)) == 1


@pytest.mark.parametrize("form", ["rays", "camera"])
def test_the_estimator_learns_the_rays(form):
    """A few Adam steps on the auxiliary loss alone bring the estimate to the true rays of
    the training cameras (the clips differ by camera, so icwm can tell them apart)."""
    model = _model("icwm", ray_estimate_form=form).train()
    b = _batch(16, seed=5, azimuths=(30.0, 120.0, 240.0, 330.0))
    opt = torch.optim.Adam(model.ray_estimator.parameters(), lr=3e-3)

    def ray_error() -> float:
        extras: dict = {}
        model(b, extras=extras)
        return extras["ray_loss"]

    before = float(ray_error().detach())
    for _ in range(150):
        opt.zero_grad()
        ray_error().backward()
        opt.step()
    assert float(ray_error().detach()) < 0.2 * before


def test_ray_estimate_trains_through_run_training(tmp_path):
    base = tiny_config(tmp_path, "icwm")
    small = dataclasses.replace(base.model.small, ray_estimate=True)
    cfg = dataclasses.replace(base, model=dataclasses.replace(base.model, small=small))
    run_dir = run_training(cfg)
    model, tokenizer, saved = load_model(run_dir)
    assert saved.model.small.ray_estimate and model.ray_estimator is not None
    from icwm.data.dataset import DemoDataset, collate

    ds = DemoDataset(saved.data)
    batch = RayMapCollate(collate, ds.psis, saved.model.image_size)([ds[0], ds[1]])
    assert torch.isfinite(model.loss(batch))
    ids = model.generate({k: v for k, v in batch.items() if k != "ray_map"}, max_new_tokens=8)
    assert len(ids) == 2 and all(0 <= i < tokenizer.vocab_size for row in ids for i in row)


def test_noisy_truth_trains_the_policy_on_the_true_rays_and_evaluates_on_the_estimate():
    """ray_policy_input="noisy_truth": in the loss the policy reads the true rays (plus
    noise), so the map changes the logits there; without extras (evaluation) it reads the
    estimate as before; and the estimator learns from the auxiliary loss alone."""
    model, b = _model("icwm", ray_policy_input="noisy_truth", ray_truth_noise=0.0), _batch()
    rolled = {**b, "ray_map": torch.roll(b["ray_map"], 1, dims=0)}
    train = model(b, extras={})[0]
    assert not torch.allclose(model(rolled, extras={})[0], train)
    plain = _model("icwm")  # the same seed: the same weights, the "estimate" mode
    torch.testing.assert_close(model(b)[0], plain(b)[0])
    torch.testing.assert_close(model(rolled)[0], model(b)[0])

    model.zero_grad()
    model.loss(b).backward()
    from_loss = [p.grad.clone() for p in model.ray_estimator.parameters()]
    model.zero_grad()
    extras: dict = {}
    model(b, extras=extras)
    (model.cfg.small.ray_estimate_weight * extras["ray_loss"]).backward()
    wanted = [p.grad for p in model.ray_estimator.parameters()]
    for g, want in zip(from_loss, wanted, strict=True):
        torch.testing.assert_close(g, want)


def test_noisy_truth_adds_noise_of_the_given_size():
    b = _batch()
    quiet = _model("mv", ray_policy_input="noisy_truth", ray_truth_noise=0.0)
    loud = _model("mv", ray_policy_input="noisy_truth", ray_truth_noise=1.0)
    torch.manual_seed(1)
    a = quiet(b, extras={})[0]
    torch.testing.assert_close(quiet(b, extras={})[0], a)  # no noise: the same logits
    assert not torch.allclose(loud(b, extras={})[0], loud(b, extras={})[0])


def test_noisy_truth_needs_the_estimator():
    with pytest.raises(ValueError, match="needs ray_estimate=True"):
        _model("icwm", ray_estimate=False, ray_policy_input="noisy_truth")
    with pytest.raises(ValueError, match="valid: estimate, noisy_truth"):
        _model("icwm", ray_policy_input="truth")


def test_true_ray_map_replaces_the_estimate_with_the_teachers_input():
    """ModelPolicy(ray_source="truth") puts ``true_ray_map`` in the batch: the model then
    reads the true rays where its estimate went, which for a noisy_truth model at zero
    noise is exactly the input it trained on."""
    model, b = _model("icwm", ray_policy_input="noisy_truth", ray_truth_noise=0.0), _batch()
    teacher = model(b, extras={})[0]
    query = {k: v for k, v in b.items() if k != "ray_map"}
    estimate = model(query)[0]
    truth = model({**query, "true_ray_map": b["ray_map"]})[0]
    torch.testing.assert_close(truth, teacher)
    assert not torch.allclose(truth, estimate)
    rolled = model({**query, "true_ray_map": torch.roll(b["ray_map"], 1, dims=0)})[0]
    assert not torch.allclose(rolled, truth)


def test_policy_ray_source_truth_supplies_the_true_camera():
    from icwm.envs.psi import SystemConfig
    from icwm.policy.icwm_policy import ModelPolicy
    from support.synthetic_models import TOKENIZER

    model = _model("mv")
    policy = ModelPolicy(model, TOKENIZER, ray_source="truth")
    obs = {"keypoints": np.zeros((ENV.n_keypoints, 2), np.float32)}
    with pytest.raises(ValueError, match="call set_system"):
        policy.query_batch(obs, "reach")
    psi = SystemConfig(camera=ENV.camera(120.0))
    policy.set_system(psi)
    batch = policy.query_batch(obs, "reach")
    want = ray_map(psi.camera, model.cfg.image_size)
    np.testing.assert_allclose(batch["true_ray_map"][0].numpy(), want)
    assert "true_ray_map" not in ModelPolicy(model, TOKENIZER).query_batch(obs, "reach")
    assert policy.predict_action(obs, "reach").shape[1] == 7
    assert policy.metadata()["ray_source"] == "truth"
    turned = ModelPolicy(model, TOKENIZER, ray_source="truth", ray_truth_azimuth_error_deg=15)
    turned.set_system(psi)
    np.testing.assert_allclose(
        turned.query_batch(obs, "reach")["true_ray_map"][0].numpy(),
        ray_map(ENV.camera(135.0), model.cfg.image_size),
    )
    assert not np.allclose(ray_map(ENV.camera(135.0), model.cfg.image_size), want)
    with pytest.raises(ValueError, match="needs ray_source='truth'"):
        ModelPolicy(model, TOKENIZER, ray_truth_azimuth_error_deg=15)
    with pytest.raises(ValueError, match="has none"):
        ModelPolicy(_model("mv", ray_estimate=False), TOKENIZER, ray_source="truth")
    with pytest.raises(ValueError, match="valid: estimate, clips_geometry, truth"):
        ModelPolicy(model, TOKENIZER, ray_source="oracle")


@pytest.mark.parametrize("align_corners", [True, False])
def test_orbit_rays_are_the_ray_maps_rays(align_corners):
    """The closed-form rays of the "camera" estimate equal icwm.envs.raymap's map read at
    the same points (exactly at pixel centres; to bilinear precision between them)."""
    import math

    from icwm.envs.psi import CameraConfig
    from icwm.models.encoders import read_rays
    from icwm.models.ray_estimate import orbit_rays

    cams = [CameraConfig(azimuth_deg=az, elevation_deg=el, distance=d, fovy_deg=f)
            for az, el, d, f in ((135.0, 28.0, 1.42, 41.0), (330.0, 50.0, 1.0, 45.0))]  # fmt: skip
    size = 16
    maps = torch.from_numpy(np.stack([ray_map(c, size) for c in cams]))
    camera = {
        "azimuth": torch.tensor([math.radians(c.azimuth_deg) for c in cams]),
        "elevation": torch.tensor([math.radians(c.elevation_deg) for c in cams]),
        "distance": torch.tensor([c.distance for c in cams]),
        "fovy": torch.tensor([math.radians(c.fovy_deg) for c in cams]),
    }
    centres = (torch.arange(size) + 0.5) / size * 2 - 1  # pixel centres, align_corners=False
    if align_corners:
        centres = torch.linspace(-1, 1, size)
    grid = torch.stack(torch.meshgrid(centres, centres, indexing="xy"), -1).reshape(1, -1, 2)
    points = grid.expand(2, -1, -1)
    exact = orbit_rays(camera, points, size, align_corners)
    torch.testing.assert_close(exact, read_rays(maps, points, align_corners), atol=2e-6, rtol=0)
    between = torch.rand(2, 40, 2, generator=torch.Generator().manual_seed(0)) * 1.8 - 0.9
    torch.testing.assert_close(
        orbit_rays(camera, between, size, align_corners),
        read_rays(maps, between, align_corners),
        atol=2e-3,
        rtol=0,
    )


def test_the_camera_heads_nominal_camera_is_the_simulators():
    """ray_estimate restates CameraConfig's defaults (a model does not import envs): a zero
    head output must be the simulator's nominal camera."""
    from icwm.envs.psi import CameraConfig
    from icwm.models import ray_estimate

    nominal = CameraConfig()
    restated = (
        ray_estimate.NOMINAL_ELEVATION_DEG,
        ray_estimate.NOMINAL_DISTANCE,
        ray_estimate.NOMINAL_FOVY_DEG,
        ray_estimate.NOMINAL_LOOKAT,
    )
    assert restated == (nominal.elevation_deg, nominal.distance, nominal.fovy_deg, nominal.lookat)


def test_the_camera_estimate_is_a_real_cameras_rays():
    """Whatever its weights, the "camera" form's rays are unit directions with moments
    perpendicular to them, all through one centre: some orbit camera's rays."""
    model = _model("icwm", ray_estimate_form="camera")
    assert model.ray_estimator.head[-1].out_features == 5
    b = _batch(3)
    features = model.obs_encoder.encode(torch.as_tensor(b["query_obs"])).float()
    rays = model.estimate_rays(features, model.encode_context(b))
    d, m = rays[..., :3], rays[..., 3:]
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(d.shape[:2]))
    torch.testing.assert_close((d * m).sum(-1), torch.zeros(d.shape[:2]), atol=1e-6, rtol=0)
    # one centre c for all K rays of a row: m_k = c x d_k = -[d_k]x c, solved for c
    zero = torch.zeros_like(d[..., 0])
    skew = torch.stack([
        torch.stack([zero, -d[..., 2], d[..., 1]], -1),
        torch.stack([d[..., 2], zero, -d[..., 0]], -1),
        torch.stack([-d[..., 1], d[..., 0], zero], -1),
    ], -2)  # [B, K, 3, 3]  # fmt: skip
    a, rhs = -skew.reshape(len(d), -1, 3), m.reshape(len(d), -1, 1)
    centre = torch.linalg.lstsq(a, rhs).solution
    torch.testing.assert_close(a @ centre, rhs, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="ray_estimate=True"):
        _model("icwm", ray_estimate=False, ray_estimate_form="camera")


def test_noisy_camera_trains_the_policy_on_a_moved_cameras_rays():
    """The teacher input of ray_policy_input="noisy_camera": without noise, the true
    camera's rays at the keypoints (as the map gives them); with it, another camera's
    (still one centre, unit directions), different in every call; evaluation (no map) reads
    the estimate, and a training batch without camera_params is refused by name."""
    b = _batch()
    still = _model("icwm", ray_policy_input="noisy_camera", ray_truth_noise=0.0,
                   ray_camera_noise=(0.0, 0.0, 0.0, 0.0))  # fmt: skip
    features = still.obs_encoder.encode(torch.as_tensor(b["query_obs"])).float()
    true = still.obs_encoder.rays_at_points(features, b["ray_map"])
    torch.testing.assert_close(still.moved_camera_rays(features, b), true, atol=5e-3, rtol=0)
    moved = _model("icwm", ray_policy_input="noisy_camera", ray_truth_noise=0.0)
    torch.manual_seed(0)
    r1, r2 = moved.moved_camera_rays(features, b), moved.moved_camera_rays(features, b)
    assert (r1 - true).abs().max() > 0.01 and (r1 - r2).abs().max() > 0.01
    torch.testing.assert_close(r1[..., :3].norm(dim=-1), torch.ones(r1.shape[:2]))
    torch.testing.assert_close((r1[..., :3] * r1[..., 3:]).sum(-1), torch.zeros(r1.shape[:2]),
                               atol=1e-6, rtol=0)  # fmt: skip
    without = {k: v for k, v in b.items() if k != "ray_map"}
    torch.testing.assert_close(moved(without)[0], moved(without)[0])  # no noise at evaluation
    with pytest.raises(ValueError, match="camera_params"):
        moved({k: v for k, v in b.items() if k != "camera_params"}, extras={})


def test_ray_map_collate_adds_the_camera_params():
    from icwm.envs.psi import CameraConfig, SystemConfig

    psi = SystemConfig(camera=CameraConfig(azimuth_deg=90.0, elevation_deg=30.0, distance=1.2))
    out = RayMapCollate(lambda rows: {"psi_key": [r["k"] for r in rows]}, {"a": psi}, 8)(
        [{"k": "a"}]
    )
    assert out["ray_map"].shape == (1, 6, 8, 8)
    torch.testing.assert_close(
        out["camera_params"],
        torch.tensor([[np.pi / 2, np.radians(30.0), 1.2, np.radians(45.0)]], dtype=torch.float32),
    )


def test_orbit_camera_rays_refuse_random_crop(tmp_path):
    """A crop shifts the image's principal point: no orbit camera has those rays."""
    from icwm.errors import UserError

    base = tiny_config(tmp_path, "icwm")
    for small in ({"ray_estimate_form": "camera"}, {"ray_policy_input": "noisy_camera"}):
        s = dataclasses.replace(base.model.small, ray_estimate=True, **small)
        with pytest.raises(UserError, match="random_crop"):
            dataclasses.replace(base, model=dataclasses.replace(base.model, small=s), random_crop=2)
