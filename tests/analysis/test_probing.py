"""icwm analyze probing end to end: one condition per strategy, MV once, resumable."""

from icwm import cli
from icwm.eval.results import ResultStore
from support.evalkit import TINY_EVAL, csv_rows


def test_probing_end_to_end(tiny_runs, tmp_path):
    out = tmp_path / "an"
    argv = ["analyze", "probing", "--icwm", tiny_runs["icwm"], "--mv", tiny_runs["mv"],
            "--out-dir", str(out), "--strategies", "random", "z", *TINY_EVAL]  # fmt: skip
    cli.main(argv)
    recs = ResultStore(out / "results.jsonl").records()
    by_label = {}
    for r in recs:
        by_label.setdefault(r.model, []).append(r)
    assert sorted(by_label) == ["icwm@random", "icwm@z", "mv"]
    assert all(len(v) == 2 for v in by_label.values())  # 2 views x 1 episode
    assert {r.strategy for r in by_label["icwm@z"]} == {"z"}
    assert all(r.error is None for r in recs), [r.error for r in recs if r.error]
    rows = csv_rows(out / "probing_success.csv")
    assert {r["condition"] for r in rows} == {"MV", "ICWM (random)", "ICWM (z)"}
    for cond in ("MV", "ICWM (random)", "ICWM (z)"):  # the pooled row sums the views
        mine = [r for r in rows if r["condition"] == cond]
        views = [r for r in mine if r["azimuth"] != "avg"]
        (avg,) = [r for r in mine if r["azimuth"] == "avg"]
        assert sorted(r["azimuth"] for r in views) == ["135", "45"]
        assert int(avg["trials"]) == sum(int(r["trials"]) for r in views) == 2
        assert int(avg["successes"]) == sum(int(r["successes"]) for r in views)
        label = {"MV": "mv", "ICWM (random)": "icwm@random", "ICWM (z)": "icwm@z"}[cond]
        assert int(avg["successes"]) == sum(r.success for r in by_label[label])
    md = (out / "analysis_probing.md").read_text()
    assert "| ICWM (z) |" in md and "| MV |" in md and "Δ vs random" in md
    cli.main(argv)  # resumes: nothing is evaluated twice
    assert len(ResultStore(out / "results.jsonl").records()) == len(recs)
    # icwm report gathers the analysis section next to the results file.
    cli.main(["report", "--results", str(out / "results.jsonl"), "--out-dir",
              str(tmp_path / "rep"), "--no-figures"])  # fmt: skip
    assert "## Analysis: probing strategies" in (tmp_path / "rep" / "report.md").read_text()
