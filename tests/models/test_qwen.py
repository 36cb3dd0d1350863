"""The Qwen2.5-VL backbone on a tiny random checkpoint written to a temporary directory and
loaded back with the same code a user with Qwen2.5-VL-3B-Instruct runs."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

pytest.importorskip("transformers", minversion="5.0")

from icwm.models.config import ModelConfig  # noqa: E402
from icwm.models.qwen import QwenConfig, build_qwen_model  # noqa: E402
from icwm.models.qwen.sequence import pixel_values  # noqa: E402
from icwm.models.qwen.tiny import write_tiny_checkpoint  # noqa: E402
from icwm.tokenizers.binning import BinningTokenizer  # noqa: E402

N_CLIPS, IMAGE, CHUNK = 2, 56, 5
QCFG = QwenConfig(dtype="float32", image_size=IMAGE)  # 56 px -> 4x4 patches -> 4 tokens


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("qwen") / "tiny-qwen2.5-vl")


@pytest.fixture(scope="module")
def action_tokenizer():
    return BinningTokenizer(time_horizon=CHUNK, action_dim=7, normalizer=None, n_bins=32)


def make_model(checkpoint, action_tokenizer, variant="icwm", qcfg=QCFG, seed=0):
    torch.manual_seed(seed)
    cfg = ModelConfig(
        variant=variant,
        backbone="qwen",
        obs_mode="rgb",
        n_context=N_CLIPS,
        chunk=CHUNK,
        max_action_tokens=12,
        qwen=QwenConfig(path=str(checkpoint)),
    )
    return build_qwen_model(cfg, action_tokenizer, qcfg)


@pytest.fixture(scope="module")
def icwm(checkpoint, action_tokenizer):
    return make_model(checkpoint, action_tokenizer)


def make_batch(action_tokenizer, b=2, n=N_CLIPS, seed=0, size=64):
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (b, CHUNK, 7)).astype(np.float32)
    return {
        "query_obs": torch.as_tensor(rng.integers(0, 256, (b, 3, size, size), dtype=np.uint8)),
        "context_start": torch.as_tensor(rng.integers(0, 256, (b, n, 3, size, size), np.uint8)),
        "context_end": torch.as_tensor(rng.integers(0, 256, (b, n, 3, size, size), np.uint8)),
        "context_actions": torch.as_tensor(
            rng.uniform(-1, 1, (b, n, CHUNK, 7)), dtype=torch.float32
        ),
        "context_mask": torch.ones(b, n, dtype=torch.bool),
        "instruction": ["pick up the black bowl", "put the red block in the basket"][:b],
        "camera": torch.tensor([[30.0, 35.0], [60.0, 35.0]])[:b],
        "actions": torch.as_tensor(actions),
    }


def row(batch, b=0):
    return {k: v[b] for k, v in batch.items()}


def count(ids, token_id):
    return sum(int(t == token_id) for t in ids)


# --- the sequence ------------------------------------------------------------------------


def test_pixel_values_match_the_hf_image_processor(checkpoint):
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    hf = Qwen2VLImageProcessorPil.from_pretrained(checkpoint)
    images = torch.randint(0, 256, (3, 3, IMAGE, IMAGE), dtype=torch.uint8)
    ref = hf(images=[im.numpy() for im in images], return_tensors="pt")
    ours, grid = pixel_values(images, IMAGE, _spec(checkpoint))
    assert torch.equal(grid, ref["image_grid_thw"])
    torch.testing.assert_close(ours, ref["pixel_values"].float(), atol=1e-5, rtol=1e-5)


def _spec(checkpoint):
    from icwm.models.qwen.loading import load_patch_spec

    return load_patch_spec(checkpoint)


def test_icwm_sequence_has_2n_plus_1_images_and_the_action_tokens(icwm, action_tokenizer):
    batch = make_batch(action_tokenizer)
    sample = {
        **row(batch),
        "action_tokens": torch.tensor(action_tokenizer.encode(batch["actions"][0])),
    }
    enc = icwm.builder.encode(sample, with_target=True)
    cfg = icwm.backbone.config
    per_image = (IMAGE // 14) ** 2 // 4
    assert len(enc.images) == 2 * N_CLIPS + 1
    assert count(enc.ids, cfg.vision_start_token_id) == 2 * N_CLIPS + 1
    assert count(enc.ids, cfg.image_token_id) == (2 * N_CLIPS + 1) * per_image
    action_ids = set(icwm.vocab.token_ids.tolist())
    n_action = sum(int(t in action_ids) for t in enc.ids)
    assert n_action == (N_CLIPS + 1) * CHUNK * 7  # binning: T*D ids per clip and per target
    assert count(enc.ids, icwm.vocab.end_id) == 1
    # The query image opens the non-context part.
    assert enc.ids[enc.prefix_len] == cfg.vision_start_token_id
    assert count(enc.ids[: enc.prefix_len], cfg.vision_start_token_id) == 2 * N_CLIPS
    text = icwm.tokenizer.decode(enc.ids[enc.prefix_len :])
    assert "Task: pick up the black bowl" in text and "<|im_start|>assistant" in text


def test_labels_are_masked_up_to_the_first_answer_action_token(icwm, action_tokenizer):
    batch = make_batch(action_tokenizer)
    target = action_tokenizer.encode(batch["actions"][0])
    enc = icwm.builder.encode({**row(batch), "action_tokens": torch.tensor(target)}, True)
    labels = enc.labels()
    first = next(i for i, t in enumerate(labels) if t != -100)
    answer = icwm.vocab.to_tokens(target) + [icwm.vocab.end_id]
    assert first == enc.target_start > enc.prefix_len
    assert labels[first : first + len(answer)] == answer
    assert all(t == -100 for t in labels[first + len(answer) :])  # <|im_end|> etc.
    # The context's action tokens (clips) come before: they are never labels.
    assert any(t in set(icwm.vocab.token_ids.tolist()) for t in enc.ids[:first])
    # Padding (-100) in action_tokens is stripped, not encoded.
    padded = torch.tensor([*target, -100, -100])
    assert icwm.builder.encode({**row(batch), "action_tokens": padded}, True).labels() == labels


def test_variants_and_context_mask(checkpoint, action_tokenizer, icwm):
    batch = make_batch(action_tokenizer, n=3)
    batch["context_mask"][0, 1] = False  # a padding clip
    enc = icwm.builder.encode(row(batch), with_target=False)
    assert len(enc.images) == 2 * 2 + 1
    mv = make_model(checkpoint, action_tokenizer, "mv")
    enc_mv = mv.builder.encode(row(batch), with_target=False)
    assert len(enc_mv.images) == 1 and "Clip" not in mv.tokenizer.decode(enc_mv.ids)
    exp = make_model(checkpoint, action_tokenizer, "exp")
    text = exp.tokenizer.decode(exp.builder.encode(row(batch), with_target=False).ids)
    assert "Camera azimuth 30.0 degrees, elevation 35.0 degrees." in text


def test_prompt_level_ablations(icwm, action_tokenizer):
    batch = make_batch(action_tokenizer)
    full = icwm.builder.encode(row(batch), False)
    no_img = icwm.builder.encode(row(batch), False, ablation="no_images")
    assert len(no_img.images) == 1 and "[no image]" in icwm.tokenizer.decode(no_img.ids)
    no_act = icwm.builder.encode(row(batch), False, ablation="no_actions")
    assert len(no_act.images) == len(full.images) and len(no_act.ids) < len(full.ids)
    with pytest.raises(ValueError, match="valid are"):
        icwm.builder.encode(row(batch), False, ablation="nope")


# --- training ------------------------------------------------------------------------------


def test_one_training_step_lowers_the_loss(checkpoint, action_tokenizer):
    model = make_model(checkpoint, action_tokenizer, seed=1)
    batch = make_batch(action_tokenizer, seed=3)  # no action_tokens: computed from actions
    # Plain gradient descent: one step along the gradient must lower this batch's loss.
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    before = model.loss(batch)
    opt.zero_grad()
    before.backward()
    opt.step()
    after = model.loss(batch)
    assert torch.isfinite(before) and after.item() < before.item() - 0.05


@pytest.mark.slow  # peft's import and a second model: ~15 s here
def test_lora_and_gradient_checkpointing_train_only_adapters_and_action_rows(
    checkpoint, action_tokenizer
):
    pytest.importorskip("peft")
    qcfg = dataclasses.replace(QCFG, lora_rank=4, gradient_checkpointing=True)
    model = make_model(checkpoint, action_tokenizer, qcfg=qcfg)
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    assert names and all("lora_" in n or "token_adapter" in n for n in names), names
    assert not any("visual" in n for n in names)
    assert any(getattr(m, "gradient_checkpointing", False) for m in model.backbone.modules())
    model.train()
    batch = make_batch(action_tokenizer, seed=4)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    losses = []
    for _ in range(2):
        loss = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]


# --- generation ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(checkpoint, action_tokenizer):
    """A model whose action-token rows differ: the resize starts them all near the mean
    row, so an untrained model would emit one repeated id and hide position mistakes."""
    model = make_model(checkpoint, action_tokenizer, seed=2)
    rows = model.vocab.allowed_ids
    with torch.no_grad():
        emb = model.backbone.get_input_embeddings().weight  # tied with the output head
        emb[rows] = torch.randn(len(rows), emb.shape[1]) * 0.5
    return model.eval()


def test_generation_returns_decodable_action_ids_only(trained, action_tokenizer):
    batch = make_batch(action_tokenizer, seed=6)
    out = trained.generate(batch, max_new_tokens=8)
    assert len(out) == 2 and all(1 <= len(ids) <= 8 for ids in out)
    for ids in out:
        assert all(isinstance(i, int) and 0 <= i < action_tokenizer.vocab_size for i in ids)
        assert action_tokenizer.decode(ids).shape == (CHUNK, 7)
    # Default budget: max_action_tokens; min_new_tokens holds the end token back.
    assert all(len(ids) <= 12 for ids in trained.generate(batch))
    assert [len(ids) for ids in trained.generate(batch, max_new_tokens=5, min_new_tokens=5)] == [
        5,
        5,
    ]


def test_cached_and_uncached_generation_agree(trained, action_tokenizer):
    batch = make_batch(action_tokenizer, seed=7)
    context = trained.encode_context(batch)
    prefixes = context.prefixes()
    assert len(context) == len(prefixes) == 2
    enc = trained.builder.encode(row(batch), False)
    assert prefixes[0].ids == enc.ids[: enc.prefix_len]
    # First-step logits of the two paths.
    full, _, pos_full = trained._prefill(enc.ids, enc.images, 0, None)
    suffix, query = enc.ids[enc.prefix_len :], enc.images[-1:]
    start = prefixes[0].next_position
    cached, _, pos_cached = trained._prefill(suffix, query, start, copy.deepcopy(prefixes[0].cache))
    torch.testing.assert_close(cached, full, atol=1e-4, rtol=1e-4)
    assert pos_cached == pos_full
    # A wrong offset changes the logits: the comparison above can fail.
    shifted, _, _ = trained._prefill(suffix, query, start + 7, copy.deepcopy(prefixes[0].cache))
    assert not torch.allclose(shifted, full, atol=1e-4)
    # Whole generations, per-row caches, reused twice (the cache must not be consumed).
    uncached = trained.generate(batch, max_new_tokens=10)
    assert trained.generate(batch, context_cache=context, max_new_tokens=10) == uncached
    assert trained.generate(batch, context_cache=context, max_new_tokens=10) == uncached
    assert len({tuple(ids) for ids in uncached}) == 2 or len(set(uncached[0])) > 1
    # One cache shared by every row; the query part alone need not carry the context.
    query_only = {k: batch[k] for k in ("query_obs", "instruction", "camera")}
    shared = trained.generate(query_only, context_cache=prefixes[:1], max_new_tokens=10)
    assert shared[0] == uncached[0]
    with pytest.raises(ValueError, match="context_cache has 3 entries"):
        trained.generate(batch, context_cache=prefixes + prefixes[:1])


def test_selecting_clips_of_a_pool_matches_passing_them(trained, action_tokenizer):
    pool = make_batch(action_tokenizer, b=1, n=20, seed=8)  # 20 probes > max_context
    context = trained.encode_context(pool)
    index = torch.tensor([7, 2])
    held = context.select(index)
    assert context.select(index) is held  # memoised: a held sample reuses its prefix
    query = {k: pool[k] for k in ("query_obs", "instruction", "camera")}
    chosen = {k: pool[k][:, index] for k in ("context_start", "context_actions", "context_end")}
    expected = trained.generate({**query, **chosen}, max_new_tokens=6)
    assert trained.generate(query, context_cache=held, max_new_tokens=6) == expected
    with pytest.raises(ValueError, match="exceed max_context"):
        trained.generate(pool, max_new_tokens=2)


def test_suffix_positions_equal_the_full_sequence_positions(icwm, action_tokenizer):
    enc = icwm.builder.encode(row(make_batch(action_tokenizer)), False)
    ids = torch.tensor([enc.ids])
    _, grid = icwm._vision(enc.images)
    full = icwm._positions(ids, grid, None)
    p = enc.prefix_len
    prefix = icwm._positions(ids[:, :p], grid[:-1], None)
    suffix = icwm._positions(ids[:, p:], grid[-1:], None) + int(prefix.max()) + 1
    assert torch.equal(full[:, :, :p], prefix) and torch.equal(full[:, :, p:], suffix)
    # Image tokens share a temporal index and spread over height/width.
    img = (ids[0] == icwm.backbone.config.image_token_id).nonzero().flatten()[:4]
    assert len(set(full[0, 0, img].tolist())) == 1 and len(set(full[1, 0, img].tolist())) == 2


# --- configuration errors ----------------------------------------------------------------


def test_bad_configs_raise_clear_errors(tmp_path, action_tokenizer):
    with pytest.raises(ValueError, match="multiple of 28"):
        QwenConfig(image_size=100)
    with pytest.raises(ValueError, match="dtype"):
        QwenConfig(dtype="int8")
    with pytest.raises(ValueError, match="image_size=64"):
        build_qwen_model(ModelConfig(backbone="qwen", obs_mode="rgb"), action_tokenizer)
    cfg = ModelConfig(backbone="qwen", obs_mode="rgb", image_size=224)
    with pytest.raises(ValueError, match=r"qwen\.path"):
        build_qwen_model(cfg, action_tokenizer)
    with pytest.raises(FileNotFoundError, match="not a Qwen2.5-VL checkpoint"):
        build_qwen_model(cfg.with_qwen(path=str(tmp_path)), action_tokenizer)
    with pytest.raises(ValueError, match="obs_mode must be 'rgb'"):
        build_qwen_model(ModelConfig(backbone="qwen"), action_tokenizer)


def test_weights_round_trip_through_safetensors_like_a_training_checkpoint(
    tmp_path, checkpoint, action_tokenizer, trained
):
    import safetensors.torch

    safetensors.torch.save_model(trained, str(tmp_path / "model.safetensors"))  # tied rows
    fresh = make_model(checkpoint, action_tokenizer, seed=9).eval()
    batch = make_batch(action_tokenizer, b=1, seed=10)
    safetensors.torch.load_model(fresh, str(tmp_path / "model.safetensors"))
    expected = trained.generate(batch, max_new_tokens=6)
    assert fresh.generate(batch, max_new_tokens=6) == expected


# --- cached == uncached for any image size and every ablation -----------------------------

PROMPT_ABLATIONS = ("none", "no_actions", "no_images", "no_context")


@pytest.mark.parametrize("size", [64, IMAGE])  # the env's 64 px (resized) and the model's
def test_cached_equals_uncached_for_every_ablation(trained, action_tokenizer, size):
    """Same pixel values fed to the vision tower, first-step logits within 1e-4 and the same
    generated ids, with one context cache reused across ablations (keyed by them)."""
    batch = make_batch(action_tokenizer, b=1, n=3, seed=11, size=size)
    query = {k: batch[k] for k in ("query_obs", "instruction", "camera")}
    seen: list[torch.Tensor] = []
    vision = trained._vision

    def recording(images):
        out = vision(images)
        if out[0] is not None:
            seen.append(out[0])
        return out

    context = trained.encode_pool(batch)  # built under "none"; others built on first use
    try:
        trained._vision = recording
        for ablation in PROMPT_ABLATIONS:
            trained.set_ablation(ablation)
            seen.clear()
            uncached = trained.generate(batch, max_new_tokens=8)
            full_pixels = torch.cat(seen)
            seen.clear()
            cached = trained.generate(query, context_cache=context, max_new_tokens=8)
            assert cached == uncached, ablation
            # The prefix's images were patched in encode_prefixes; re-encode to record them.
            seen.clear()
            prefix = trained.encode_prefixes(batch)[0]
            enc = trained.builder.encode(row(batch), False, ablation)
            suffix, query_image = enc.ids[enc.prefix_len :], enc.images[-1:]
            start, kv = prefix.next_position, copy.deepcopy(prefix.cache)
            first, _, _ = trained._prefill(suffix, query_image, start, kv)
            assert torch.equal(torch.cat(seen), full_pixels), ablation
            full_logits, _, _ = trained._prefill(enc.ids, enc.images, 0, None)
            torch.testing.assert_close(first, full_logits, atol=1e-4, rtol=0)
    finally:
        del trained._vision
        trained.set_ablation("none")
    assert set(context._prefixes) == set(PROMPT_ABLATIONS)  # one prefix per ablation


def test_a_prefix_of_another_ablation_is_refused(trained, action_tokenizer):
    batch = make_batch(action_tokenizer, b=1, seed=12)
    prefixes = trained.encode_context(batch).prefixes()  # "none"
    trained.set_ablation("no_images")
    try:
        with pytest.raises(ValueError, match="built with ablation 'none'"):
            trained.generate(batch, context_cache=prefixes, max_new_tokens=2)
    finally:
        trained.set_ablation("none")
    with pytest.raises(ValueError, match="valid are"):
        trained.set_ablation("false_context")  # data-side: the policy swaps the pool
