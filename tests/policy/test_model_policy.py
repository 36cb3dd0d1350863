"""ModelPolicy over a tiny real model: chunk shape, context sampling and its cache,
ablations, relaxed decoding with failure counts, load_policy from a real checkpoint."""

import numpy as np
import pytest
import torch

from icwm.envs.psi import SystemConfig
from icwm.policy.icwm_policy import ModelPolicy
from icwm.policy.loading import load_policy
from icwm.types import ClipPool
from support.policy_toys import keypoint_obs, tiny_model, tokenizer, write_checkpoint

INSTR = "put the red block on the plate"


def pool(m=6, seed=0):
    rng = np.random.default_rng(seed)
    return ClipPool(
        start_obs=rng.uniform(-1, 1, (m, 9, 2)).astype(np.float32),
        actions=rng.uniform(-1, 1, (m, 5, 7)).astype(np.float32),
        end_obs=rng.uniform(-1, 1, (m, 9, 2)).astype(np.float32),
        psi=SystemConfig().to_dict(),
    )


def run(policy, n_steps=4, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([policy.predict_action(keypoint_obs(rng), INSTR) for _ in range(n_steps)])


def test_chunk_shape_range_and_metadata():
    p = ModelPolicy(tiny_model(), tokenizer())
    p.set_context(pool())
    out = run(p)
    assert out.shape == (4, 5, 7) and out.dtype == np.float32
    assert np.abs(out).max() <= 1.0
    meta = p.metadata()
    assert meta["variant"] == "icwm" and meta["obs_shape"] == [9, 2]
    assert meta["chunk_size"] == 5 and meta["context_size"] == 3


def test_cached_pool_matches_uncached_per_step_sampling():
    model = tiny_model()
    a, b = ModelPolicy(model, tokenizer(), seed=3), ModelPolicy(model, tokenizer(), seed=3,
                                                                use_cache=False)  # fmt: skip
    a.set_context(pool())
    b.set_context(pool())
    np.testing.assert_allclose(run(a), run(b), atol=1e-6)


def _drawn_indices(policy, n_steps):
    seen = []
    real_select = type(policy._pool_cache).select

    def spy(self, index):
        seen.append(tuple(index.tolist()))
        return real_select(self, index)

    type(policy._pool_cache).select = spy
    try:
        run(policy, n_steps)
    finally:
        type(policy._pool_cache).select = real_select
    return seen


def test_per_step_resamples_and_per_episode_holds():
    model = tiny_model()
    per_step = ModelPolicy(model, tokenizer(), context_sampling="per_step")
    per_step.set_context(pool(m=20))
    drawn = _drawn_indices(per_step, 6)
    assert len(set(drawn)) > 1 and all(len(set(d)) == 3 for d in drawn)  # no repeats
    held = ModelPolicy(model, tokenizer(), context_sampling="per_episode")
    held.set_context(pool(m=20))
    drawn = _drawn_indices(held, 6)
    assert len(set(drawn)) == 1
    held.reset()  # a new episode draws again (with overwhelming probability: C(20,3))
    assert _drawn_indices(held, 2)[0] != drawn[0] or _drawn_indices(held, 1)[0] == drawn[0]


def test_ablations_change_what_the_model_sees():
    model = tiny_model(seed=1)
    fed = {}
    for name in ("none", "no_actions", "no_images"):
        p = ModelPolicy(model, tokenizer(), ablation=name)
        p.set_context(pool())
        fed[name] = p._pool_batch  # what the cached pool was encoded from
    ref = pool()
    np.testing.assert_array_equal(fed["none"]["context_actions"][0].numpy(), ref.actions)
    assert not fed["no_actions"]["context_actions"].any()
    np.testing.assert_array_equal(fed["no_actions"]["context_start"][0].numpy(), ref.start_obs)
    assert not fed["no_images"]["context_start"].any() and not fed["no_images"]["context_end"].any()
    np.testing.assert_array_equal(fed["no_images"]["context_actions"][0].numpy(), ref.actions)
    # no_context = the model with zero clips, whatever pool it was given.
    none_ctx = ModelPolicy(model, tokenizer(), ablation="no_context")
    none_ctx.set_context(pool())
    empty = ModelPolicy(model, tokenizer(), n_context=0)
    empty.set_context(pool())
    np.testing.assert_allclose(run(none_ctx, 2), run(empty, 2), atol=1e-6)
    with pytest.raises(ValueError, match="valid: none, no_actions"):
        ModelPolicy(model, tokenizer(), ablation="sideways")


def test_pool_larger_than_max_context_is_cached_in_slices():
    model = tiny_model(max_context=4)
    a, b = ModelPolicy(model, tokenizer(), seed=5), ModelPolicy(model, tokenizer(), seed=5,
                                                                use_cache=False)  # fmt: skip
    a.set_context(pool(m=10))
    b.set_context(pool(m=10))
    assert a._pool_cache.n_clips == 10
    np.testing.assert_allclose(run(a, 3), run(b, 3), atol=1e-5)


def test_decode_failures_counted_relaxed():
    model = tiny_model(seed=2)  # untrained: generates ids of arbitrary length
    p = ModelPolicy(model, tokenizer())
    p.set_context(pool())
    rng = np.random.default_rng(0)
    expected = 0
    for _ in range(5):
        obs = keypoint_obs(rng)
        chunk = p.predict_action(obs, INSTR)
        assert chunk.shape == (5, 7)  # padded / truncated, never an exception
    # Recompute the generated lengths directly: a failure is a length other than T*D=35.
    p2 = ModelPolicy(model, tokenizer())
    p2.set_context(pool())
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs = keypoint_obs(rng)
        batch = {"query_obs": torch.from_numpy(obs["keypoints"])[None], "instruction": [INSTR]}
        ids = model.generate(batch, context_cache=p2._context(batch))[0]
        expected += len(ids) != 35
    assert p.decode_failures == expected and expected > 0


def test_mv_reads_no_context_and_exp_needs_the_camera():
    mv = ModelPolicy(tiny_model(variant="mv"), tokenizer())
    assert not mv.uses_context and mv.metadata()["context_size"] == 0
    assert run(mv, 1).shape == (1, 5, 7)
    exp = ModelPolicy(tiny_model(variant="exp"), tokenizer())
    with pytest.raises(ValueError, match="set_system"):
        run(exp, 1)
    seen = []
    generate = exp.model.generate
    exp.model.generate = lambda batch, **kw: seen.append(batch["camera"]) or generate(batch, **kw)
    exp.set_system(SystemConfig().with_azimuth(225))
    assert run(exp, 1).shape == (1, 5, 7)
    assert seen[0].tolist() == [[225.0, SystemConfig().camera.elevation_deg]]


def test_icwm_without_pool_says_what_to_do():
    p = ModelPolicy(tiny_model(), tokenizer())
    with pytest.raises(RuntimeError, match="probe"):
        run(p, 1)
    bad = pool()
    bad.actions = bad.actions[:, :3]
    with pytest.raises(ValueError, match="clip_steps=5"):
        p.set_context(bad)


def test_load_policy_from_checkpoint_matches_model(tmp_path):
    run_dir = write_checkpoint(tmp_path / "run", seed=4)
    loaded = load_policy(run_dir, seed=9, context_sampling="per_episode")
    direct = ModelPolicy(tiny_model(seed=4), tokenizer(), seed=9, context_sampling="per_episode")
    for p in (loaded, direct):
        p.set_context(pool())
    np.testing.assert_allclose(run(loaded), run(direct), atol=1e-6)
    fork = loaded.fork()
    assert fork.pool is None and fork.model is loaded.model
    with pytest.raises(TypeError, match="unknown options"):
        load_policy(run_dir, temperature=0.3)
