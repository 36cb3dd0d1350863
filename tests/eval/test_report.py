import csv

import pytest

from icwm.errors import UserError
from icwm.eval import report as report_mod
from icwm.eval.config import ReportConfig
from icwm.eval.report import build_report, register_section
from icwm.eval.results import EpisodeRecord, ResultStore
from icwm.eval.stats import wilson_interval


def _write(store, model, az, outcomes, ablation="none", task="t0"):
    for ep, ok in enumerate(outcomes):
        store.append(
            EpisodeRecord(
                model=model, suite="spatial", task=task, azimuth_deg=az, psi_key=f"az{az}",
                psi={}, episode=ep, seed=ep, success=bool(ok), steps=10 + ep,
                ablation=ablation, decode_failures=1 if model == "icwm" else 0,
            )
        )  # fmt: skip


@pytest.fixture
def results(tmp_path):
    a = ResultStore(tmp_path / "a" / "icwm.jsonl")
    _write(a, "icwm", 30.0, [1, 1, 1, 0])  # seen 3/4
    _write(a, "icwm", 45.0, [1, 0, 0, 0])  # unseen
    _write(a, "icwm", 135.0, [0, 0], task="t0")
    _write(a, "icwm", 135.0, [1, 0], task="t1")  # -> 135: 1/4; unseen total 2/8
    _write(a, "icwm", 45.0, [0, 0, 0, 0], ablation="no_images")
    _write(a, "icwm", 135.0, [1, 0, 0, 0], ablation="no_images")  # unseen 1/8
    b = ResultStore(tmp_path / "b" / "mv.jsonl")
    _write(b, "mv", 30.0, [1, 0, 1, 0])  # seen 2/4
    _write(b, "mv", 45.0, [0, 0, 0, 0])
    _write(b, "mv", 135.0, [0, 0, 0, 1])  # unseen 1/8
    return [a.path, b.path]


def _csv_rows(out):
    with open(out / "results.csv") as f:
        return {(r["label"], r["viewpoint"]): r for r in csv.DictReader(f)}


def test_report_numbers_match_hand_counts(results, tmp_path):
    out = tmp_path / "report"
    md_path = build_report(results, out, make_figures=False)
    rows = _csv_rows(out)
    expected = {
        ("icwm", "30"): (3, 4), ("icwm", "45"): (1, 4), ("icwm", "135"): (1, 4),
        ("icwm", "seen_avg"): (3, 4), ("icwm", "unseen_avg"): (2, 8),
        ("icwm / w/o img.", "unseen_avg"): (1, 8), ("mv", "seen_avg"): (2, 4),
        ("mv", "unseen_avg"): (1, 8),
    }  # fmt: skip
    for key, (k, n) in expected.items():
        row = rows[key]
        assert (int(row["successes"]), int(row["trials"])) == (k, n), key
        assert float(row["rate"]) == pytest.approx(k / n)
        low, high = wilson_interval(k, n)
        assert float(row["ci_low"]) == pytest.approx(low, abs=1e-6)
        assert float(row["ci_high"]) == pytest.approx(high, abs=1e-6)
    assert int(rows[("icwm", "30")]["decode_failures"]) == 4
    assert rows[("icwm", "30")]["mean_steps"] == "11.50"  # steps 10..13

    md = md_path.read_text()
    # Main table: the icwm row, viewpoint cells then seen and unseen averages.
    icwm_row = next(line for line in md.splitlines() if line.startswith("| icwm |"))
    assert "75.0 [30, 95]" in icwm_row  # 3/4: Wilson [0.301, 0.954]
    assert icwm_row.rstrip(" |").endswith("25.0 [7.1, 59.1]")  # 2/8 unseen
    assert "| model | 30° | 45°* | 135°* | Seen avg | Unseen avg |" in md
    # Ablation table: w/o img. unseen avg 1/8 = 12.5 vs full 2/8 = 25.0 -> -50%.
    assert "| avg | 25.0 | 12.5 (-50.0%) |" in md


def test_figures_and_analysis_hook(results, tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    (out / "analysis_tsne.md").write_text("## t-SNE of Psi(T)\n\nclusters: 6\n")
    (results[0].parent / "gifs").mkdir()
    (results[0].parent / "gifs" / "t0_az45_ep0.gif").write_bytes(b"GIF89a")

    @register_section
    def extra(summary, out_dir):
        return f"## Conditions\n\n{len(summary.conditions)} conditions"

    try:
        md = build_report(results, out).read_text()
    finally:
        report_mod._SECTION_HOOKS.remove(extra)
    for name in ("spatial_polar.png", "spatial_splits.png", "spatial_icwm_random_ablation.png"):
        png = out / "figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"figures/{name}" in md
    assert "## t-SNE of Psi(T)" in md and "clusters: 6" in md
    assert "## Conditions\n\n3 conditions" in md
    assert "t0_az45_ep0" in md


def test_report_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="no results files"):
        build_report([], tmp_path)
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    with pytest.raises(ValueError, match="hold no episodes"):
        build_report([empty], tmp_path)


def test_compare_pairs_runs_by_checkpoint_and_scene(tmp_path):
    # Two runs of each model, each run's episodes split over two files (as when more
    # scenes are evaluated later): the runs are the checkpoint folders, not the files.
    paths = []
    for model, wins in (("icwm_geo", {0, 1, 2}), ("mv", {0})):
        for seed in (0, 1):
            for part, episodes in enumerate(((0, 1), (2, 3))):
                store = ResultStore(tmp_path / f"{model}_s{seed}_{part}.jsonl")
                for ep in episodes:
                    store.append(
                        EpisodeRecord(
                            model=model, suite="s", task="t", azimuth_deg=135.0,
                            psi_key="az135", psi={}, episode=ep, seed=7,
                            success=ep in wins, steps=5,
                            checkpoint=f"/elsewhere/run{part}/checkpoints/{model}_s{seed}",
                        )
                    )  # fmt: skip
                paths.append(store.path)
    md = build_report(paths, tmp_path / "r", make_figures=False, compare=("icwm_geo", "mv"))
    row = next(line for line in md.read_text().splitlines() if line.startswith("| unseen |"))
    # 6/8 - 2/8 = +50.0 points, over the 4 scenes, 2 runs each
    assert row.startswith("| unseen | +50.0 [") and row.endswith("| 4 | 2 / 2 |")
    assert "| seen |" not in md.read_text()  # no seen episodes: no row

    with pytest.raises(UserError, match=r"no episodes of \['exp'\].*'icwm_geo', 'mv'"):
        build_report(paths, tmp_path / "r2", make_figures=False, compare=("exp", "mv"))
    assert not (tmp_path / "r2").exists()  # refused before anything was written
    with pytest.raises(UserError, match="two model labels"):
        ReportConfig(compare=("icwm_geo",))
