"""The small backbone: shapes, loss masking, context cache, ablations, variants, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from icwm.models import ModelConfig, build_model
from icwm.models.ablations import ABLATIONS, apply_context_ablation
from icwm.models.config import SmallBackboneConfig
from icwm.train.synthetic import SyntheticReach
from support.synthetic_models import ENV, TINY, TOKENIZER

pytestmark = pytest.mark.usefixtures("one_thread")


def make(cfg: ModelConfig = TINY, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(cfg, TOKENIZER).eval()


def batch(n: int = 4, seed: int = 0, azimuths=(30.0, 120.0)) -> dict:
    return ENV.batch(n, azimuths, np.random.default_rng(seed))


def test_forward_shapes_and_generate_ids_in_vocab():
    model, b = make(), batch()
    logits, targets = model(b)
    length = 2 * 7  # chunk x action dims, one id each for the uniform tokenizer
    assert logits.shape == (4, length + 1, TOKENIZER.vocab_size + 1)
    assert targets.shape == (4, length + 1)
    ids = model.generate(b, max_new_tokens=6)
    assert len(ids) == 4 and all(len(row) <= 6 for row in ids)
    assert all(0 <= i < TOKENIZER.vocab_size for row in ids for i in row)


def test_loss_is_nll_of_action_tokens_and_end_only():
    model, b = make(), batch()
    tokens = torch.full((4, 5), -100)
    tokens[:, :3] = torch.tensor([[1, 2, 3], [4, 5, 6], [7, 8, 9], [0, 0, 0]])
    tokens[0, 3:] = torch.tensor([10, 11])  # row 0 is longer: 5 ids
    b = {**b, "action_tokens": tokens}
    logits, targets = model(b)
    expected_targets = torch.full((4, 6), -100)
    expected_targets[:, :3] = tokens[:, :3]
    expected_targets[0, 3:5] = torch.tensor([10, 11])
    end = TOKENIZER.vocab_size
    expected_targets[0, 5] = end
    expected_targets[1:, 3] = end
    assert torch.equal(targets, expected_targets)
    manual = F.cross_entropy(logits.flatten(0, 1), expected_targets.flatten(), ignore_index=-100)
    assert torch.allclose(model.loss(b), manual)
    # Nothing before the action tokens is a target: logits at query positions are not returned,
    # and the loss has no gradient path to positions after a row's end token.
    logits.retain_grad()
    F.cross_entropy(logits.flatten(0, 1), targets.flatten(), ignore_index=-100).backward()
    assert logits.grad[1:, 4:].abs().sum() == 0


def test_cached_and_uncached_give_same_logits_and_ids():
    model, b = make(), batch()
    cache = model.encode_context(b)
    query_only = {k: v for k, v in b.items() if not k.startswith("context")}
    uncached, _ = model(b)
    cached, _ = model(query_only, context_cache=cache)
    assert torch.allclose(uncached, cached, atol=1e-5)
    assert model.generate(b) == model.generate(query_only, context_cache=cache)


@pytest.mark.parametrize("attention", ["per_clip", "causal"])
def test_pool_cache_select_equals_encoding_the_selected_clips(attention):
    model = make(TINY.with_small(context_attention=attention))
    pool = batch(1, seed=3)
    big = SyntheticReach(n_context=8, chunk=2).batch(1, (30.0,), np.random.default_rng(3))
    pool = {**pool, **{k: big[k] for k in big if k.startswith("context")}}
    pool_cache = model.encode_context(pool)
    pick = torch.tensor([6, 1, 4])
    chosen = {k: pool[k][:, pick.numpy()] for k in pool if k.startswith("context")}
    direct = model.encode_context({**pool, **chosen})
    selected = model.run_context(pool_cache.select(pick))
    assert (selected.kv is None) is False
    for (k1, v1), (k2, v2) in zip(direct.kv, selected.kv, strict=True):
        assert torch.allclose(k1, k2, atol=1e-5) and torch.allclose(v1, v2, atol=1e-5)
    # A batch-1 cache serves a batch of queries (one deployment, several observations).
    queries = batch(3, seed=4, azimuths=(30.0,))
    expanded, _ = model(
        {k: v for k, v in queries.items() if not k.startswith("context")}, context_cache=selected
    )
    rows = [
        model(
            {
                **{
                    k: v[i : i + 1] if k != "instruction" else v[i : i + 1]
                    for k, v in queries.items()
                },
                **chosen,
            }
        )[0]
        for i in range(3)
    ]
    assert torch.allclose(expanded, torch.cat(rows), atol=1e-5)


def test_incremental_generation_matches_teacher_forced_argmax():
    model, b = make(seed=1), batch()
    ids = model.generate(b)
    length = max(map(len, ids))
    tokens = torch.full((4, length), -100)
    for i, row in enumerate(ids):
        tokens[i, : len(row)] = torch.tensor(row, dtype=torch.long)
    logits, _ = model({**b, "action_tokens": tokens})
    greedy = logits.argmax(-1)
    for i, row in enumerate(ids):
        assert greedy[i, : len(row)].tolist() == row
        if len(row) < TINY.max_action_tokens:
            assert greedy[i, len(row)] == TOKENIZER.vocab_size  # it stopped at the end token


def test_fused_per_clip_context_is_a_set_and_padding_clips_are_ignored():
    model, b = make(), batch()
    base, _ = model(b)
    perm = [2, 0, 1]
    shuffled = {**b, **{k: b[k][:, perm] for k in b if k.startswith("context")}}
    assert torch.allclose(model(shuffled)[0], base, atol=1e-5)
    padded = dict(b)
    rng = np.random.default_rng(9)
    extra = (4, 1, ENV.n_keypoints, 2)
    padded["context_start"] = np.concatenate([b["context_start"], rng.normal(size=extra)], 1)
    padded["context_end"] = np.concatenate([b["context_end"], rng.normal(size=extra)], 1)
    padded["context_actions"] = np.concatenate(
        [b["context_actions"], rng.normal(size=(4, 1, 5, 7)).astype(np.float32)], 1
    )
    padded["context_mask"] = np.concatenate([b["context_mask"], np.zeros((4, 1), bool)], 1)
    assert torch.allclose(model(padded)[0], base, atol=1e-5)


def test_context_reaches_the_prediction_only_for_icwm():
    b = batch()
    other = apply_context_ablation(b, "no_actions")
    icwm = make()
    assert not torch.allclose(icwm(b)[0], icwm(other)[0])
    for variant in ("mv", "exp"):
        model = make(dataclasses.replace(TINY, variant=variant))
        assert torch.equal(model(b)[0], model(other)[0])


def test_exp_reads_the_camera_angle_as_numbers():
    model = make(dataclasses.replace(TINY, variant="exp"))
    b = batch()
    assert "camera azimuth" in model.instruction_texts(b)[0]
    moved = {**b, "camera": b["camera"] + np.array([7.0, 0.0], np.float32)}  # unseen angles
    assert not torch.allclose(model(b)[0], model(moved)[0])
    ids, values = model.words.encode(["camera azimuth 47.5 zzz"], 6)
    assert model.words.itos[ids[0, 2]] == "<num>" and values[0, 2] == pytest.approx(47.5)
    assert model.words.itos[ids[0, 3]] == "<unk>"


@pytest.mark.parametrize("layout", ["fused", "separate"])
@pytest.mark.parametrize("obs_mode", ["keypoints", "rgb"])
def test_variants_have_equal_parameter_counts(layout, obs_mode):
    cfg = dataclasses.replace(TINY, obs_mode=obs_mode, image_size=16).with_small(clip_layout=layout)
    counts = {
        v: sum(p.numel() for p in make(dataclasses.replace(cfg, variant=v)).parameters())
        for v in ("mv", "exp", "icwm")
    }
    assert len(set(counts.values())) == 1, counts


def test_rgb_and_separate_layout_run_and_cache_matches():
    cfg = dataclasses.replace(
        TINY,
        obs_mode="rgb",
        image_size=16,
        clip_layout="separate",
        tokens_per_image=2,
        conv_channels=(8, 8),
    )
    model = make(cfg)
    rng = np.random.default_rng(0)
    b = batch()
    b["query_obs"] = rng.integers(0, 255, (4, 3, 16, 16), dtype=np.uint8)
    b["context_start"] = rng.integers(0, 255, (4, 3, 3, 16, 16), dtype=np.uint8)
    b["context_end"] = rng.integers(0, 255, (4, 3, 3, 16, 16), dtype=np.uint8)
    logits, _ = model(b)
    assert model.tokens_per_clip == 5 and torch.isfinite(logits).all()
    query_only = {k: v for k, v in b.items() if not k.startswith("context")}
    cached, _ = model(query_only, context_cache=model.encode_context(b))
    assert torch.allclose(logits, cached, atol=1e-5)


@pytest.mark.parametrize("layout", ["fused", "separate"])
def test_keypoint_tokens_one_token_per_keypoint_with_fourier_features(layout):
    cfg = TINY.with_small(clip_layout=layout, keypoint_tokens=True, keypoint_frequencies=3)
    model, b = make(cfg), batch()
    k = ENV.n_keypoints
    assert cfg.image_tokens == k and model.query_len == k + cfg.small.max_instruction_words + 1
    assert model.tokens_per_clip == (2 * k + 1 if layout == "separate" else 1)
    features, tokens = model.obs_encoder(torch.as_tensor(b["query_obs"]))
    assert features.shape == (4, 2 * k * 7) and tokens.shape == (4, k, cfg.small.d_model)
    # a keypoint's token depends on that keypoint only (plus its index embedding)
    moved = torch.as_tensor(b["query_obs"]).clone()
    moved[:, 1] += 0.3
    _, tokens2 = model.obs_encoder(moved)
    changed = (tokens2 - tokens).abs().amax(dim=(0, 2)) > 1e-6
    assert changed.tolist() == [i == 1 for i in range(k)]
    logits, _ = model(b)
    query_only = {key: v for key, v in b.items() if not key.startswith("context")}
    cached, _ = model(query_only, context_cache=model.encode_context(b))
    assert torch.allclose(logits, cached, atol=1e-5)
    assert len(model.generate(apply_context_ablation(b, "no_context"), max_new_tokens=2)) == 4


def test_ablations_change_only_what_they_name():
    b = batch()
    for name in ABLATIONS[:-1]:
        out = apply_context_ablation(b, name)
        changed = {k for k in b if not np.array_equal(np.asarray(out[k]), np.asarray(b[k]))}
        expected = {
            "none": set(),
            "no_actions": {"context_actions"},
            "no_images": {"context_start", "context_end"},
            "no_context": {"context_start", "context_actions", "context_end", "context_mask"},
        }[name]
        assert changed == expected, name
    assert not out["context_actions"].shape[1]  # no_context: N = 0
    assert np.all(apply_context_ablation(b, "no_actions")["context_actions"] == 0)
    assert np.all(apply_context_ablation(b, "no_images")["context_start"] == 0)
    with pytest.raises(ValueError, match="false_clips"):
        apply_context_ablation(b, "false_context")
    false = batch(seed=5, azimuths=(210.0,))
    out = apply_context_ablation(b, "false_context", {k: false[k] for k in false if "context" in k})
    assert np.array_equal(out["context_start"], false["context_start"])
    assert np.array_equal(out["query_obs"], b["query_obs"])
    with pytest.raises(ValueError, match="no_actions, no_images"):
        apply_context_ablation(b, "no_clips")


def test_no_context_ablation_runs_with_zero_clips():
    model, b = make(), batch()
    logits, _ = model(apply_context_ablation(b, "no_context"))
    assert torch.isfinite(logits).all()


def test_bad_config_and_bad_input_raise_clear_errors():
    with pytest.raises(ValueError, match="variant"):
        ModelConfig(variant="bc")
    with pytest.raises(ValueError, match="clip_layout"):
        ModelConfig(small=SmallBackboneConfig(clip_layout="three"))
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(small=SmallBackboneConfig(d_model=30, n_head=4))
    with pytest.raises(ValueError, match="n_context"):
        ModelConfig(n_context=20, max_context=16)
    model, b = make(), batch()
    with pytest.raises(ValueError, match="query_obs has shape"):
        model.loss({**b, "query_obs": np.zeros((4, ENV.n_keypoints + 1, 2), np.float32)})
    with pytest.raises(ValueError, match="clip_steps"):
        model.loss({**b, "context_actions": b["context_actions"][:, :, :2]})
    with pytest.raises(ValueError, match="action_tokens must be ids"):
        model.loss({**b, "action_tokens": torch.tensor([[TOKENIZER.vocab_size]] * 4)})


def test_tiny_overfit_drives_the_loss_down():
    torch.manual_seed(0)
    model = build_model(TINY, TOKENIZER).train()
    b = batch(6, seed=11)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = float(model.loss(b))
    for _ in range(100):
        loss = model.loss(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.1 * first, (first, float(loss))
    model.eval()
    ids = model.generate(b)
    assert ids == [TOKENIZER.encode(a) for a in b["actions"]]


def _ray(camera, pixel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of synthetic.project: camera centre and direction of the ray through a pixel."""
    import math

    eye = np.array(camera.position())
    forward = np.array(camera.lookat) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    t = math.tan(math.radians(camera.fovy_deg) / 2.0)
    return eye, forward + pixel[0] * t * right - pixel[1] * t * up


def test_synthetic_reach_is_well_posed_keypoints_and_camera_fix_the_expert_action():
    """Given the camera, the keypoints determine the scene (targets on the table, the ee above
    its shadow), so the expert's label is a function of the inputs; without those cues a
    free 3-D point is ambiguous along its ray and no model can fit the labels."""
    from icwm.train.synthetic import COLORS, expert_chunk

    env = SyntheticReach(n_context=0, chunk=3)
    b = env.batch(16, (45.0, 300.0), np.random.default_rng(3))
    for kp, (az, _), text, actions in zip(
        b["query_obs"], b["camera"], b["instruction"], b["actions"], strict=True
    ):
        camera = env.camera(az)

        def on_table(pixel, camera=camera):
            eye, ray = _ray(camera, pixel)
            return eye - eye[2] / ray[2] * ray

        shadow = on_table(kp[1])
        eye, ray = _ray(camera, kp[0])
        s = (shadow[:2] - eye[:2]) @ ray[:2] / (ray[:2] @ ray[:2])  # ray point above the shadow
        ee = eye + s * ray
        goal = on_table(kp[2 + COLORS.index(text.split()[2])])
        np.testing.assert_allclose(expert_chunk(ee, goal, 3), actions, atol=1e-3)
    legacy = SyntheticReach(table_targets=False, shadow_keypoint=False)
    assert legacy.n_keypoints == env.n_keypoints - 1


def test_clip_bilinear_feeds_commanded_times_seen_motion():
    """clip_bilinear: the clip encoder's input gains sum(a[:6]) (outer) (f(o_e) - f(o_s)):
    an x command that moved feature 1 lights product (x, 1) only, a y command (y, 1)."""
    from icwm.models.encoders import FusedClipEncoder

    cfg = TINY.with_small(clip_bilinear=True)
    enc = FusedClipEncoder(cfg, feature_dim=4)
    assert enc.mlp[0].in_features == 4 * 3 + cfg.clip_steps * 7 + 6 * 4
    start, end = torch.zeros(2, 4), torch.tensor([[0.0, 1.0, 0.0, 0.0]] * 2)
    actions = torch.zeros(2, cfg.clip_steps, 7)
    actions[0, 0, 0], actions[1, 0, 1] = 1.0, 1.0  # x vs y commanded
    captured = {}
    enc.mlp[0].register_forward_hook(lambda m, i, o: captured.update(x=i[0]))
    enc(start, actions, end)
    products = captured["x"][:, -24:].view(2, 6, 4)
    assert products[0, 0, 1] == 1.0 and products[0].abs().sum() == 1.0
    assert products[1, 1, 1] == 1.0 and products[1].abs().sum() == 1.0
    model = make(cfg)
    assert model.encode_context(batch()).clip_tokens.shape[-1] == cfg.small.d_model
    with pytest.raises(ValueError, match="clip_layout='fused' only"):
        cfg.with_small(clip_layout="separate")
