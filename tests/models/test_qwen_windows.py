"""Parallel clip windows (QwenConfig.clip_windows="parallel") on a tiny random Qwen2.5-VL:
the mask the model uses, clip isolation, and cached == uncached for any selection."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

pytest.importorskip("transformers", minversion="5.0")

from icwm.models.config import ModelConfig  # noqa: E402
from icwm.models.qwen import QwenConfig, build_qwen_model  # noqa: E402
from icwm.models.qwen.tiny import write_tiny_checkpoint  # noqa: E402
from icwm.models.qwen.windows import segments, window_mask  # noqa: E402
from icwm.tokenizers.binning import BinningTokenizer  # noqa: E402

IMAGE, CHUNK = 56, 5
PARALLEL = QwenConfig(dtype="float32", image_size=IMAGE, clip_windows="parallel")
QUERY_KEYS = ("query_obs", "instruction", "camera")


@pytest.fixture(scope="module")
def action_tokenizer():
    return BinningTokenizer(time_horizon=CHUNK, action_dim=7, normalizer=None, n_bins=32)


@pytest.fixture(scope="module")
def model(tmp_path_factory, action_tokenizer):
    path = write_tiny_checkpoint(tmp_path_factory.mktemp("qwen") / "tiny-qwen2.5-vl")
    torch.manual_seed(2)
    cfg = ModelConfig(
        variant="icwm", backbone="qwen", obs_mode="rgb", qwen_path=str(path), n_context=5,
        chunk=CHUNK, max_action_tokens=10,
    )  # fmt: skip
    m = build_qwen_model(cfg, action_tokenizer, PARALLEL)
    rows = m.vocab.allowed_ids
    with torch.no_grad():  # distinct action rows (an untrained model repeats one id)
        emb = m.backbone.get_input_embeddings().weight
        emb[rows] = torch.randn(len(rows), emb.shape[1]) * 0.5
    return m.eval()


def make_batch(b=1, n=3, seed=0, size=64):
    rng = np.random.default_rng(seed)
    img = lambda *s: torch.as_tensor(rng.integers(0, 256, (*s, 3, size, size), np.uint8))  # noqa: E731
    return {
        "query_obs": img(b),
        "context_start": img(b, n),
        "context_end": img(b, n),
        "context_actions": torch.as_tensor(
            rng.uniform(-1, 1, (b, n, CHUNK, 7)), dtype=torch.float32
        ),
        "context_mask": torch.ones(b, n, dtype=torch.bool),
        "instruction": ["pick up the black bowl", "put the red block in the basket"][:b],
        "camera": torch.tensor([[30.0, 35.0], [60.0, 35.0]])[:b],
        "actions": torch.as_tensor(rng.uniform(-1, 1, (b, CHUNK, 7)), dtype=torch.float32),
    }


def row(batch, b=0):
    return {k: v[b] for k, v in batch.items()}


def test_clips_share_a_start_position_and_the_query_follows(model):
    enc = model.builder.encode(row(make_batch(n=3)), False)
    assert enc.clip_spans is not None and len(enc.clip_spans) == 3
    ids = torch.tensor(enc.ids)
    _, grid = model._vision(enc.images)
    from icwm.models.qwen.windows import window_positions

    pos = window_positions(model, ids, grid, enc)
    starts = {int(pos[0, s]) for s, _ in enc.clip_spans}
    assert starts == {enc.clip_spans[0][0]}  # all clips at P (the preamble is text only)
    top = max(int(pos[:, s:e].max()) for s, e in enc.clip_spans)
    assert int(pos[:, enc.prefix_len].min()) == top + 1
    # Each clip's ids are the same whatever its slot (no numbering).
    clips = [enc.ids[s:e] for s, e in enc.clip_spans]
    assert len({len(c) for c in clips}) == 1 and "Clip 2" not in model.tokenizer.decode(enc.ids)


def test_mask_blocks_clip_to_clip_attention_and_is_what_the_model_uses(model):
    seg = torch.tensor([[0, 0, 1, 1, 2, 2, 3, 3, -1]])
    ok = window_mask(seg, torch.float32)[0, 0] == 0
    assert ok[3, 2] and ok[3, 0] and not ok[4, 2] and not ok[5, 3] and ok[6, 5] and ok[7, 2]
    assert not ok[2, 3] and not ok[6, 8] and ok[8, 8] and not ok[8, 7]
    # Changing clip 2 leaves clip 1's outputs unchanged in the model's own forward.
    batch = make_batch(n=2, seed=1)
    enc = model.builder.encode(row(batch), False)
    assert segments(enc).tolist().count(1) == enc.clip_spans[0][1] - enc.clip_spans[0][0]
    other = copy.deepcopy(batch)
    other["context_start"][0, 1] = 255 - other["context_start"][0, 1]
    other["context_actions"][0, 1] = -other["context_actions"][0, 1]
    (s1, e1), (s2, e2) = enc.clip_spans

    def kv(b):
        e = model.builder.encode(row(b), False)
        _, cache, _ = model._prefill(e.ids, e.images, 0, None, None, e)
        return cache.layers[-1].keys, cache.layers[-1].values

    (k_a, v_a), (k_b, v_b) = kv(batch), kv(other)
    torch.testing.assert_close(k_a[:, :, :e1], k_b[:, :, :e1], atol=1e-5, rtol=0)
    torch.testing.assert_close(v_a[:, :, :e1], v_b[:, :, :e1], atol=1e-5, rtol=0)
    assert not torch.allclose(v_a[:, :, s2:e2], v_b[:, :, s2:e2], atol=1e-3)  # clip 2 changed
    assert not torch.allclose(v_a[:, :, -3:], v_b[:, :, -3:], atol=1e-4)  # the query sees it
    # The same run under a plain causal mask differs: the window mask is in effect.
    e = model.builder.encode(row(batch), False)
    causal, _, _ = model._prefill(e.ids, e.images, 0, None)
    windowed, _, _ = model._prefill(e.ids, e.images, 0, None, None, e)
    assert not torch.allclose(causal, windowed, atol=1e-4)


@pytest.mark.parametrize("size", [64, IMAGE])
def test_selections_of_a_pool_cached_equal_uncached_for_every_ablation(model, size):
    pool = make_batch(n=8, seed=3, size=size)  # > the 5 clips a step uses
    query = {k: pool[k] for k in QUERY_KEYS}
    context = model.encode_pool(pool)
    prefills = []
    real = model._prefill

    def counting(ids, *args, **kw):
        prefills.append(len(ids))
        return real(ids, *args, **kw)

    try:
        for ablation in ("none", "no_actions", "no_images", "no_context"):
            model.set_ablation(ablation)
            firsts = []
            for pick in ([7, 2, 6, 0, 3], [2, 7]):
                index = torch.tensor(pick)
                chosen = {
                    k: pool[k][:, index]
                    for k in ("context_start", "context_actions", "context_end")
                }
                full = {**query, **chosen}
                enc = model.builder.encode(row(full), False, ablation)
                uncached, _, _ = real(enc.ids, enc.images, 0, None, None, enc)
                selection = context.select(index)
                prefix = selection.prefixes()[0]
                assert prefix.ids == enc.ids[: enc.prefix_len]
                model._prefill = counting
                prefills.clear()
                first, _, _ = model._prefill(
                    enc.ids[enc.prefix_len :], enc.images[-1:], prefix.next_position,
                    copy.deepcopy(prefix.cache),
                )  # fmt: skip
                model._prefill = real
                torch.testing.assert_close(first, uncached, atol=1e-4, rtol=0)
                ids = model.generate(full, max_new_tokens=8)
                assert model.generate(query, context_cache=selection, max_new_tokens=8) == ids
                firsts.append(first)
            if ablation != "no_context":  # the selection matters (the check can fail)
                assert not torch.allclose(firsts[-1], firsts[-2], atol=1e-4)
            # A new selection of already computed clips prefills nothing.
            model._prefill = counting
            prefills.clear()
            context.select(torch.tensor([6, 7])).prefixes()
            model._prefill = real
            assert prefills == [] or ablation == "no_context"
    finally:
        model._prefill = real
        model.set_ablation("none")


def test_training_loss_is_the_nll_of_the_windowed_inference_path(model, action_tokenizer):
    """The loss is computed under the same positions and mask as generation: teacher-forced
    decoding after a windowed prefill gives the same NLL."""
    from icwm.models.base import action_token_batch

    batch = make_batch(b=1, n=2, seed=4)
    batch["action_tokens"] = action_token_batch(action_tokenizer, batch["actions"])
    with torch.no_grad():
        loss = model.loss(batch)
    enc = model.builder.encode(row(batch), True)
    start = enc.target_start
    targets = enc.ids[start : start + enc.target_len]
    logits, cache, pos = model._prefill(enc.ids[:start], enc.images, 0, None, None, enc)
    nll = []
    for t in targets:
        nll.append(-torch.log_softmax(logits.float(), -1)[t])
        step = torch.tensor([[t]])
        out = model.backbone(
            input_ids=step, position_ids=torch.full((3, 1, 1), pos), cache=cache, use_cache=True
        )
        logits, cache, pos = out.logits[0, -1], out.cache, pos + 1
    torch.testing.assert_close(loss, torch.stack(nll).mean(), atol=1e-4, rtol=1e-4)
    # Under the causal layout's positions and mask the same weights give another loss.
    causal, _, _ = model._prefill(enc.ids[:start], enc.images, 0, None)
    windowed, _, _ = model._prefill(enc.ids[:start], enc.images, 0, None, None, enc)
    assert not torch.allclose(causal, windowed, atol=1e-4)


def test_bad_layouts_are_refused_by_name():
    with pytest.raises(ValueError, match="clip_windows='sideways' is not valid; valid: causal"):
        QwenConfig(clip_windows="sideways")
    with pytest.raises(ValueError, match="needs a custom attention mask"):
        QwenConfig(clip_windows="parallel", attn_implementation="flash_attention_2")
