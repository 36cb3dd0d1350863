"""SharedContextPool: rows of a view share one pool of clips, each encoded once, and the
model reading (pool, context_index) computes exactly what it computes on the gathered clips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icwm.data.dataset import collate
from icwm.models import ModelConfig, build_model
from icwm.models.config import SmallBackboneConfig
from icwm.train.batches import SharedContextPool
from icwm.train.config import TrainConfig
from icwm.train.synthetic import SyntheticReach, UniformTokenizer

N = 3
ENV = SyntheticReach(n_context=N, chunk=2)
CFG = ModelConfig(
    variant="icwm",
    n_keypoints=ENV.n_keypoints,
    n_context=N,
    chunk=2,
    max_action_tokens=16,
    small=SmallBackboneConfig(
        d_model=32, n_layer=2, n_head=2, keypoint_hidden=32, max_instruction_words=10
    ),
)
VIEWS = ["az030", "az120", "az030", "az030", "az120"]


def samples() -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for key in VIEWS:
        b = ENV.batch(1, (30.0 if key == "az030" else 120.0,), rng)
        row = {k: torch.as_tensor(v[0]) if isinstance(v, np.ndarray) else v[0]
               for k, v in b.items()}  # fmt: skip
        row["psi_key"] = key
        rows.append(row)
    return rows


def test_pool_holds_each_views_first_clips_and_rows_read_distinct_clips_of_their_view():
    raw = samples()
    plain = collate(raw)
    pooled = SharedContextPool(collate, per_view=4)(raw)
    index = pooled["context_index"]
    assert pooled["context_actions"].shape[:2] == (1, 8)  # 4 clips for each of the 2 views
    assert index.shape == (5, N)
    for b, key in enumerate(VIEWS):
        assert len(set(index[b].tolist())) == N
        view_rows = [r for r, k in enumerate(VIEWS) if k == key]
        lo = 0 if key == "az030" else 4
        assert all(lo <= i < lo + 4 for i in index[b].tolist())
        # every clip a row reads is a clip drawn for a row of its own view
        for i in index[b].tolist():
            clip = pooled["context_actions"][0, i]
            drawn = [plain["context_actions"][r, c] for r in view_rows for c in range(N)]
            assert any(torch.equal(clip, d) for d in drawn)
    # the first view's pool is its first row's 3 clips and then the next row's first
    expected = torch.cat([plain["context_actions"][0], plain["context_actions"][2, :1]])
    assert torch.equal(pooled["context_actions"][0, :4], expected)
    assert not torch.equal(index[0], index[2])  # different combinations per row


@pytest.mark.parametrize("attention", ["per_clip", "causal"])
def test_model_on_pool_equals_model_on_the_gathered_clips(attention):
    torch.manual_seed(0)
    model = build_model(CFG.with_small(context_attention=attention), UniformTokenizer(2))
    model.eval()
    pooled = SharedContextPool(collate, per_view=4)(samples())
    index = pooled["context_index"]
    gathered = dict(pooled)
    del gathered["context_index"]
    for name in ("context_start", "context_actions", "context_end", "context_mask"):
        gathered[name] = pooled[name][0][index]
    with torch.no_grad():
        a, _ = model(pooled)
        b, _ = model(gathered)
    assert torch.allclose(a, b, atol=1e-5)
    # gradients reach the clip encoder through the gather
    model.train()
    model.loss(pooled).backward()
    assert model.clip_encoder is not None
    grads = [p.grad for p in model.clip_encoder.parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_mv_batches_pass_through_and_too_small_pools_are_refused():
    raw = samples()
    mv = [{**s, "context_start": s["context_start"][:0], "context_end": s["context_end"][:0],
           "context_actions": s["context_actions"][:0], "context_mask": s["context_mask"][:0]}
          for s in raw]  # fmt: skip
    out = SharedContextPool(collate, per_view=4)(mv)
    assert "context_index" not in out
    with pytest.raises(ValueError, match="below the 3 clips"):
        SharedContextPool(collate, per_view=2)(raw)
    with pytest.raises(ValueError, match="context_pool_per_view=2"):
        TrainConfig(model=CFG, data=None, tokenizer="t", out="o", context_pool_per_view=2)
