"""The in-context Jacobian (icwm.models.calibration.context_jacobian): the ridge fit is the
least-squares map from commanded translation to each keypoint's image motion, padding clips
change nothing, and in the model it reaches the output only through the clips."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from icwm.models.cache import ContextCache
from icwm.models.calibration import JACOBIAN_SCALE, context_jacobian
from support.context_checks import assert_pool_selection_equals_direct, only_clips
from support.synthetic_models import ENV, tiny_model


def test_fit_recovers_each_keypoints_linear_map():
    torch.manual_seed(0)
    k, n, extra = 3, 20, 4  # 3 keypoints (6 features) plus 4 features that are not points
    true = torch.randn(k, 3, 2)  # keypoint k moves by u @ true[k] for a command u
    moves = torch.randn(1, n, 6)  # rotation dims are ignored by the fit
    points = torch.einsum("bnc,kcd->bnkd", moves[..., :3], true).reshape(1, n, 2 * k)
    motion = torch.cat([points, torch.randn(1, n, extra)], dim=-1)
    jac = context_jacobian(motion, moves, torch.ones(1, n, dtype=torch.bool), k, ridge=1e-6)
    assert jac.shape == (1, k, 6)
    torch.testing.assert_close(jac[0] / JACOBIAN_SCALE, true.reshape(k, 6), rtol=1e-3, atol=1e-3)
    # a camera that mirrors the image gives the negated map
    flipped = context_jacobian(-motion, moves, torch.ones(1, n, dtype=torch.bool), k, 1e-6)
    torch.testing.assert_close(flipped, -jac, rtol=1e-4, atol=1e-4)


def test_padding_clips_change_nothing_and_no_clip_gives_zeros():
    torch.manual_seed(1)
    motion, moves = torch.randn(2, 5, 8), torch.randn(2, 5, 6)
    valid = torch.ones(2, 5, dtype=torch.bool)
    ref = context_jacobian(motion, moves, valid, 4, 0.1)
    padded = context_jacobian(
        torch.cat([motion, 100 * torch.randn(2, 3, 8)], 1),
        torch.cat([moves, 100 * torch.randn(2, 3, 6)], 1),
        torch.cat([valid, torch.zeros(2, 3, dtype=torch.bool)], 1),
        4,
        0.1,
    )
    torch.testing.assert_close(padded, ref)
    none_valid = context_jacobian(motion, moves, torch.zeros(2, 5, dtype=torch.bool), 4, 0.1)
    assert torch.equal(none_valid, torch.zeros(2, 4, 6))
    empty = context_jacobian(motion[:, :0], moves[:, :0], valid[:, :0], 4, 0.1)
    assert torch.equal(empty, torch.zeros(2, 4, 6))


def test_cache_concat_keeps_the_motions():
    parts = [
        ContextCache(torch.randn(1, 2, 1, 4), torch.ones(1, 2, dtype=torch.bool),
                     [(torch.randn(1, 2, 2, 2), torch.randn(1, 2, 2, 2))], True,
                     torch.randn(1, 2, 3), torch.randn(1, 2, 6))
        for _ in range(2)
    ]  # fmt: skip
    joined = ContextCache.concat(parts)
    torch.testing.assert_close(joined.clip_motion, torch.cat([p.clip_motion for p in parts], 1))
    torch.testing.assert_close(joined.clip_moves, torch.cat([p.clip_moves for p in parts], 1))


def _model(variant: str, **small):
    return tiny_model(variant, **{"context_jacobian": True, **small})


def test_every_variant_builds_the_same_parameters():
    counts = {v: sum(p.numel() for p in _model(v).parameters()) for v in ("mv", "exp", "icwm")}
    assert len(set(counts.values())) == 1, counts
    without = sum(p.numel() for p in _model("icwm", context_jacobian=False).parameters())
    assert counts["icwm"] > without  # the observation MLP reads 6 more inputs per keypoint


def test_model_reads_the_jacobian_only_through_the_clips():
    icwm, mv = _model("icwm"), _model("mv")
    batch = ENV.batch(4, (30.0, 120.0), np.random.default_rng(0))
    cache = icwm.encode_context(batch)
    # the fit's inputs alone change the prediction (the clip tokens stay the same) ...
    moved = dataclasses.replace(cache, clip_moves=-cache.clip_moves)
    assert not torch.allclose(icwm(batch, cache)[0], icwm(batch, moved)[0])
    # ... and not once the Jacobian's input weights are zero
    first = icwm.obs_encoder.to_tokens[0]
    with torch.no_grad():
        first.weight[:, icwm.obs_encoder.feature_dim :].zero_()
    torch.testing.assert_close(icwm(batch, cache)[0], icwm(batch, moved)[0])
    # mv never sees clips: it reads zeros, whatever the clips
    flipped = dict(batch, context_actions=-torch.as_tensor(batch["context_actions"]))
    torch.testing.assert_close(mv(batch)[0], mv(flipped)[0])


def test_pool_selection_and_zero_clips():
    icwm = _model("icwm")
    batch = ENV.batch(1, (60.0,), np.random.default_rng(3))
    assert_pool_selection_equals_direct(icwm, batch, [2, 0])
    empty = only_clips(batch, slice(0, 0))
    assert torch.isfinite(icwm(empty)[0]).all() and len(icwm.generate(empty)) == 1
