"""Analyses evaluate each checkpoint under its own training conditions and say so."""

import json

import pytest

from icwm import cli
from icwm.eval.results import ResultStore
from icwm.train.conditions import CONDITIONS_FILE, FORMAT
from support.evalkit import TINY_EVAL

RECORDED = {
    "format": FORMAT, "env": "tabletop", "tasks": "reach_red_block", "layout": "disc",
    "obs_mode": "keypoints", "image_size": 64, "elevation_deg": 30.0, "camera_distance": 1.3,
    "fovy_deg": 45.0, "execute_steps": 2, "n_probes": 3,
}  # fmt: skip


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> str:
    from support.policy_toys import write_checkpoint

    run = write_checkpoint(tmp_path_factory.mktemp("cond") / "icwm", variant="icwm")
    (run / CONDITIONS_FILE).write_text(json.dumps(RECORDED))
    return str(run)


def _tiny_eval_without(*names):
    out, args = [], list(TINY_EVAL)
    while args:
        flag, value = args.pop(0), args.pop(0)
        if flag.removeprefix("--eval.") not in names:
            out += [flag, value]
    return out


def test_probing_runs_on_the_recorded_task_layout_and_camera(recorded_run, tmp_path):
    out = tmp_path / "an"
    cli.main(["analyze", "probing", "--icwm", recorded_run, "--out-dir", str(out),
              "--strategies", "random", *_tiny_eval_without("suite", "n-probes")])  # fmt: skip
    recs = ResultStore(out / "results.jsonl").records()
    assert recs and {r.task for r in recs} == {"reach_red_block"}
    assert {r.psi["camera"]["elevation_deg"] for r in recs} == {30.0}
    md = (out / "analysis_probing.md").read_text()
    assert "suite reach_red_block" in md and "TabletopBackend(layout='disc')" in md
    assert "execute_steps 2" in md and "overridden" not in md
    assert "pool of 3 probes" in md


def test_an_unasked_mismatch_stops_the_analysis_and_an_allowed_one_is_reported(
    recorded_run, tmp_path, capsys
):
    flags = [*_tiny_eval_without("suite", "n-probes"), "--eval.suite", "reach"]
    argv = ["analyze", "probing", "--icwm", recorded_run, "--out-dir", str(tmp_path / "a"),
            "--strategies", "random", *flags]  # fmt: skip
    with pytest.raises(SystemExit):
        cli.main(argv)
    assert "--suite 'reach' (trained with 'reach_red_block')" in capsys.readouterr().err
    assert not (tmp_path / "a" / "results.jsonl").exists()
    cli.main([*argv, "--eval.allow-overrides"])
    md = (tmp_path / "a" / "analysis_probing.md").read_text()
    assert "overridden: suite (trained 'reach_red_block', used 'reach')" in md


def test_perturbations_keep_the_checkpoints_layout(recorded_run, tmp_path):
    out = tmp_path / "sem"
    flags = _tiny_eval_without("suite", "n-probes")
    cli.main(["analyze", "semantic", "--icwm", recorded_run, "--out-dir", str(out),
              "--distractors", "2", "--textures", "unseen_dark", *flags])  # fmt: skip
    backends = json.loads((out / "results.jsonl.conditions.json").read_text())
    specs = [v["values"]["backend"] for v in backends.values()]  # backend_key: the config
    assert specs and all(s["type"] == "PerturbedBackend" for s in specs)
    assert all(s["base"]["layout"] == "disc" for s in specs)
    assert {r.task for r in ResultStore(out / "results.jsonl").records()} == {"reach_red_block"}
