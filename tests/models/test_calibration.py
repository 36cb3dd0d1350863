"""The in-context calibration token (icwm.models.calibration): the ridge estimate is the
least-squares command for a motion, padding clips change nothing, and in the model the
token reaches the output only through the clips."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from icwm.models.cache import ContextCache
from icwm.models.calibration import InContextCalibration
from support.context_checks import assert_pool_selection_equals_direct, only_clips
from support.synthetic_models import ENV, tiny_model


def _identity_directions(cal: InContextCalibration) -> None:
    f = cal.feature_dim
    with torch.no_grad():
        cal.directions.weight.copy_(torch.eye(f).repeat(cal.heads, 1))
        cal.directions.bias.zero_()


def test_estimate_recovers_a_linear_camera_map():
    torch.manual_seed(0)
    f, n = 4, 12
    cal = InContextCalibration(f, 8, heads=1, ridge=1e-6)
    _identity_directions(cal)
    a = torch.randn(6, f)  # the "camera": command = A @ feature motion, exactly
    motion = torch.randn(1, n, f)
    moves = motion @ a.T
    query = torch.randn(1, f)
    est = cal.estimate(query, motion, moves, torch.ones(1, n, dtype=torch.bool))
    torch.testing.assert_close(est[0, 0], a @ query[0], rtol=1e-3, atol=1e-3)
    # another camera, the same query: another command
    est2 = cal.estimate(query, motion, motion @ (-a).T, torch.ones(1, n, dtype=torch.bool))
    torch.testing.assert_close(est2, -est, rtol=1e-4, atol=1e-4)


def test_padding_clips_change_nothing():
    torch.manual_seed(1)
    cal = InContextCalibration(5, 8, heads=3, ridge=0.1)
    motion, moves, query = torch.randn(2, 4, 5), torch.randn(2, 4, 6), torch.randn(2, 5)
    valid = torch.ones(2, 4, dtype=torch.bool)
    ref = cal(query, motion, moves, valid)
    pad_motion = torch.cat([motion, 100 * torch.randn(2, 3, 5)], 1)
    pad_moves = torch.cat([moves, 100 * torch.randn(2, 3, 6)], 1)
    pad_valid = torch.cat([valid, torch.zeros(2, 3, dtype=torch.bool)], 1)
    torch.testing.assert_close(cal(query, pad_motion, pad_moves, pad_valid), ref)


def test_cache_select_and_expand_carry_the_motions():
    motion, moves = torch.randn(1, 6, 3), torch.randn(1, 6, 6)
    cache = ContextCache(torch.randn(1, 6, 1, 4), torch.ones(1, 6, dtype=torch.bool), None,
                         True, motion, moves)  # fmt: skip
    picked = cache.expand(2).select(torch.tensor([[5, 0], [2, 2]]))
    torch.testing.assert_close(picked.clip_motion[0], motion[0, [5, 0]])
    torch.testing.assert_close(picked.clip_moves[1], moves[0, [2, 2]])


def _model(variant: str):
    return tiny_model(variant, clip_bilinear=True, context_calibration=True)


def test_model_uses_the_token_only_with_clips():
    icwm, mv = _model("icwm"), _model("mv")
    assert sum(p.numel() for p in icwm.parameters()) == sum(p.numel() for p in mv.parameters())
    batch = ENV.batch(4, (30.0, 120.0), np.random.default_rng(0))
    cache = icwm.encode_context(batch)
    assert cache.clip_motion is not None and cache.clip_moves.shape[-1] == 6
    # the ridge inputs alone change the prediction (the clip tokens stay the same)
    moved = dataclasses.replace(cache, clip_moves=-cache.clip_moves)
    assert not torch.allclose(icwm(batch, cache)[0], icwm(batch, moved)[0])
    # ... and not once the token's output is switched off
    with torch.no_grad():
        icwm.calibration.to_token[-1].weight.zero_()
        icwm.calibration.to_token[-1].bias.zero_()
    torch.testing.assert_close(icwm(batch, cache)[0], icwm(batch, moved)[0])
    # mv never sees clips: its token is masked, so the clips do not matter
    flipped = dict(batch, context_actions=-torch.as_tensor(batch["context_actions"]))
    torch.testing.assert_close(mv(batch)[0], mv(flipped)[0])


def test_pool_selection_equals_encoding_the_selected_clips():
    batch = ENV.batch(1, (60.0,), np.random.default_rng(3))
    assert_pool_selection_equals_direct(_model("icwm"), batch, [2, 0])


def test_zero_clips_mask_the_token():
    """The no_context ablation feeds N=0 clips: the calibration token is masked, not a
    crash (a reshape of the empty feature motion once failed there)."""
    icwm = _model("icwm")
    batch = ENV.batch(2, (30.0, 120.0), np.random.default_rng(5))
    empty = only_clips(batch, slice(0, 0))
    cache = icwm.encode_context(empty)
    assert cache.clip_motion.shape[:2] == (2, 0)
    logits, _ = icwm(empty)
    assert torch.isfinite(logits).all()
    assert len(icwm.generate(empty)) == 2
