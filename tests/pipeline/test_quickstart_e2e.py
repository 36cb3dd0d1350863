"""The whole quickstart pipeline on the tiny preset (about 1.5 min on 2 busy cores):
every stage runs for real (MuJoCo demos, rendering, FAST, three trainings, closed-loop
evaluation, ablations, report). Asserts structure and consistency, not success."""

from __future__ import annotations

import dataclasses
import json
import re
from collections import Counter

import pytest

from icwm.envs.psi import HELDOUT_AZIMUTHS, TRAIN_AZIMUTHS
from icwm.eval.stats import rate
from icwm.pipeline import PRESETS, run_pipeline
from icwm.pipeline.steps import Layout, result_files

MODELS = ("mv", "exp", "exp_ray", "icwm")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quickstart") / "run"
    cfg = dataclasses.replace(PRESETS["tiny"], out=str(out))
    report = run_pipeline(cfg)
    return cfg, Layout(out), report


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_outputs_exist(tiny_run):
    cfg, lay, report = tiny_run
    assert report == lay.root / "report.md" and report.is_file()
    assert (lay.dataset / "icwm_dataset.json").is_file()
    assert (lay.tokenizer).is_dir() and any(lay.tokenizer.iterdir())
    for v in MODELS:
        assert (lay.run_dir(v) / "checkpoints").is_dir(), v
    for f in result_files(cfg, lay):
        assert f.is_file(), f
    assert (lay.root / "results.csv").is_file()
    assert sorted(p.name for p in (lay.root / "figures").glob("*.png"))
    assert (lay.encoder / "encoder.safetensors").is_file()  # the tiny preset pretrains it
    markers = {p.stem for p in (lay.root / "stages").glob("*.json")}
    expected = {"collect", "render", "tokenizer", "encoder", "report", "ablation_false_context"}
    assert expected <= markers


def test_every_model_and_viewpoint_has_results(tiny_run):
    cfg, lay, _ = tiny_run
    n = cfg.eval.harness.episodes  # one task in the tiny preset
    for v in MODELS:
        recs = _records(lay.results(v))
        per_view = Counter(round(r["azimuth_deg"]) for r in recs)
        assert per_view == {round(a): n for a in TRAIN_AZIMUTHS + HELDOUT_AZIMUTHS}, v
        assert {r["model"] for r in recs} == {v} and all(r["error"] is None for r in recs)
    for a in cfg.eval.ablations:
        recs = _records(lay.results("icwm", a))
        assert {r["ablation"] for r in recs} == {a}
        assert Counter(round(r["azimuth_deg"]) for r in recs) == {
            round(x): n for x in HELDOUT_AZIMUTHS
        }


def _table_row(report_text: str, label: str) -> dict[str, str]:
    lines = [ln for ln in report_text.splitlines() if ln.startswith("| model |")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    for ln in report_text.splitlines():
        cells = [c.strip() for c in ln.strip("|").split("|")]
        if cells[0] == label and len(cells) == len(header):
            return dict(zip(header, cells, strict=True))
    raise AssertionError(f"no row {label!r} in the main table")


def test_report_averages_match_the_results_files(tiny_run):
    _, lay, report = tiny_run
    text = report.read_text()
    for v in MODELS:
        recs = _records(lay.results(v))
        row = _table_row(text, v)
        for split, azimuths in (("Seen avg", TRAIN_AZIMUTHS), ("Unseen avg", HELDOUT_AZIMUTHS)):
            mine = [r for r in recs if r["azimuth_deg"] in azimuths]
            expected = rate(sum(r["success"] for r in mine), len(mine)).pct_ci()
            assert row[split] == expected, (v, split)


def test_report_has_the_ablation_table_and_stage_times(tiny_run):
    _, _, report = tiny_run
    text = report.read_text()
    assert "context ablation (unseen viewpoints)" in text
    for label in ("full", "w/o act.", "w/o img.", "w/o ctx.", "false ctx."):
        assert f"| {label} " in text or f" {label} |" in text, label
    times = re.findall(r"^\| (\w+) \| ([\d.]+) \| ([\d.]+) \|", text, re.M)
    assert {name for name, _, _ in times} >= {"collect", "train_icwm", "eval_mv", "report"}
    assert "Reading of the numbers" in text and "tasks `reach_red_block`" in text


def test_rerun_skips_finished_stages_and_prints_the_table(tiny_run, capsys):
    cfg, lay, _ = tiny_run
    before = {f: f.read_text() for f in result_files(cfg, lay)}
    capsys.readouterr()
    run_pipeline(cfg)
    out = capsys.readouterr().out
    skipped = re.findall(r"^\[(\w+)\] done earlier", out, re.M)
    # collect render (probe) tokenizer (encoder) one train per variant
    pretrain, probes = cfg.train.encoder_pretrain_steps > 0, cfg.train.context_source == "probes"
    n_train = len(cfg.train.variants)
    assert len(skipped) == len(before) + 3 + n_train + int(pretrain) + int(probes)
    assert ("encoder" in skipped) == pretrain and ("probe" in skipped) == probes
    assert "| model |" in out and "Unseen avg" in out  # the final table, on the terminal
    assert {f: f.read_text() for f in before} == before  # no episode re-run or duplicated
