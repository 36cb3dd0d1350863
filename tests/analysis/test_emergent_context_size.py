"""icwm analyze emergent and context-size end to end on tiny checkpoints."""

import numpy as np
import pytest

from icwm import cli
from icwm.eval.results import ResultStore
from support.evalkit import TINY_EVAL, csv_rows


def test_context_fed_mv_reads_the_clips(tiny_runs):
    import torch

    from icwm.analysis.emergent import context_fed_policy, first_token_probs
    from icwm.policy.loading import load_policy

    plain = load_policy(tiny_runs["mv"])
    assert not plain.uses_context  # out of the box MV skips any context
    fed = context_fed_policy(tiny_runs["mv"], n_context=3)
    assert fed.uses_context and fed.n_context == 3 and plain.model.variant == "mv"
    assert fed.metadata()["variant"] == "mv+context"
    assert torch.equal(fed.model.head.weight, plain.model.head.weight)  # same weights
    rng = np.random.default_rng(0)

    def batch(seed):
        r = np.random.default_rng(seed)
        f = lambda *s: torch.from_numpy(r.uniform(-1, 1, s).astype(np.float32))  # noqa: E731
        ctx = {
            "context_start": f(2, 3, 9, 2),
            "context_actions": f(2, 3, 5, 7),
            "context_end": f(2, 3, 9, 2),
            "context_mask": torch.ones(2, 3, dtype=bool),
        }
        return {**ctx, "query_obs": torch.from_numpy(q), "instruction": ["reach the red block"] * 2}

    q = rng.uniform(-1, 1, (2, 9, 2)).astype(np.float32)
    # Plain MV ignores whatever clips a batch holds; the fed copy's output depends on them.
    torch.testing.assert_close(first_token_probs(plain.model, batch(1)),
                               first_token_probs(plain.model, batch(2)))  # fmt: skip
    assert not torch.allclose(first_token_probs(fed.model, batch(1)),
                              first_token_probs(fed.model, batch(2)))  # fmt: skip
    with pytest.raises(ValueError, match="icwm model"):
        context_fed_policy(tiny_runs["icwm"], n_context=3)


def test_emergent_end_to_end(tiny_runs, tmp_path):
    out = tmp_path / "an"
    cli.main(["analyze", "emergent", "--mv", tiny_runs["mv"], "--icwm", tiny_runs["icwm"],
              "--out-dir", str(out), *TINY_EVAL])  # fmt: skip
    recs = ResultStore(out / "results.jsonl").records()
    assert sorted({r.model for r in recs}) == ["icwm", "mv", "mv+context"]
    fed = [r for r in recs if r.model == "mv+context"]
    assert len(fed) == 2 and all(r.n_context == 3 and r.variant == "mv+context" for r in fed)
    assert all(r.error is None for r in recs)
    rows = csv_rows(out / "emergent_success.csv")
    assert {r["condition"] for r in rows} == {"MV (no context)", "MV + context (N=3)",
                                              "ICWM (N=3)"}  # fmt: skip
    md = (out / "analysis_emergent.md").read_text()
    assert "| MV + context (N=3) |" in md and "total variation" in md


def test_context_size_end_to_end(tiny_runs, tmp_path):
    out = tmp_path / "an"
    cli.main(["analyze", "context-size", "--icwm", tiny_runs["icwm"], "--mv", tiny_runs["mv"],
              "--out-dir", str(out), "--sizes", "0", "1", "5", "--latency-steps", "3",
              *TINY_EVAL])  # fmt: skip
    recs = ResultStore(out / "results.jsonl").records()
    assert {r.model: r.n_context for r in recs} == {"mv": 0, "icwm@N0": 0, "icwm@N1": 1,
                                                    "icwm@N5": 5}  # fmt: skip
    rows = csv_rows(out / "context_size_table.csv")
    assert [(r["model"], r["n_context"]) for r in rows] == [
        ("mv", "0"), ("icwm", "0"), ("icwm", "1"), ("icwm", "5")]  # fmt: skip
    assert all(int(r["trials"]) == 2 and float(r["ms_per_step"]) > 0 for r in rows)
    for r in rows[1:]:
        label = f"icwm@N{r['n_context']}"
        assert int(r["successes"]) == sum(x.success for x in recs if x.model == label)
    assert (out / "context_size.png").stat().st_size > 1000
    assert "| ICWM N=5 | 5 |" in (out / "analysis_context_size.md").read_text()
