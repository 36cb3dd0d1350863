"""icwm.pipeline.schedule: side stages (trainings, the TCP detector) run in side processes
as soon as what they need is done, main-sequence stages wait only for the side stages they
name, and the markers, hashes and resume are the main sequence's."""

from __future__ import annotations

import functools
import json
import os

import pytest

from icwm.pipeline.schedule import check_needs, run_stages
from icwm.pipeline.stages import StageRunner
from icwm.pipeline.steps import Stage
from support.side_stages import fail, nothing, record


def _stage(dir, name, side=False, needs=(), wait_for="", work=record):
    args = (str(dir), name) + (() if work is fail else (tuple(needs), wait_for))
    return Stage(name, f"h-{name}", functools.partial(work, *args), nothing, side=side, needs=needs)


def _plan(dir):
    """data -> train_a (side) beside eval_x, which cannot finish until train_a has started
    (a sequential run would time out there); eval_a needs train_a; train_b after data."""
    return [
        _stage(dir, "data"),
        _stage(dir, "train_a", side=True, needs=("data",)),
        _stage(dir, "eval_x", wait_for="train_a"),
        _stage(dir, "eval_a", needs=("train_a",)),
        _stage(dir, "train_b", side=True, needs=("data",)),
        _stage(dir, "eval_b", needs=("train_b",)),
    ]


def test_side_stages_run_beside_the_main_sequence_after_what_they_need(tmp_path):
    out, logs = tmp_path / "run", []
    (work := tmp_path / "work").mkdir()
    runner = StageRunner(out, log=logs.append)
    run_stages(_plan(work), runner, jobs=2)
    stamp = {n: json.loads((work / f"{n}.json").read_text()) for n in
             ("data", "train_a", "eval_x", "eval_a", "train_b", "eval_b")}  # fmt: skip
    assert stamp["train_a"]["pid"] != os.getpid() != stamp["train_b"]["pid"]
    assert stamp["eval_x"]["pid"] == os.getpid()  # the main sequence stays here
    # no progress bars from the side (two bars on one terminal garble each other)
    assert stamp["train_a"]["tqdm_disable"] == "1" == stamp["train_b"]["tqdm_disable"]
    assert stamp["eval_x"]["tqdm_disable"] == os.environ.get("TQDM_DISABLE")
    assert stamp["train_a"]["start"] >= stamp["data"]["end"]
    assert stamp["eval_a"]["start"] >= stamp["train_a"]["end"]
    assert stamp["eval_b"]["start"] >= stamp["train_b"]["end"]
    assert [t.name for t in runner.timings] == [s.name for s in _plan(work)]  # plan order
    for name in ("train_a", "train_b"):  # the side runner wrote the usual markers
        marker = json.loads((out / "stages" / f"{name}.json").read_text())
        assert marker["status"] == "done" and marker["hash"] == f"h-{name}"

    logs.clear()
    again = StageRunner(out, log=logs.append)
    run_stages(_plan(work), again, jobs=2)  # everything done: skipped, no side process
    assert all(t.skipped for t in again.timings) and len(again.timings) == 6
    assert not any("queued" in line for line in logs)


def test_without_jobs_every_stage_runs_here_in_order(tmp_path):
    (work := tmp_path / "work").mkdir()
    plan = [s for s in _plan(work) if s.name != "eval_x"]  # it needs a stage beside it
    runner = StageRunner(tmp_path / "run", log=lambda _: None)
    run_stages(plan, runner, jobs=0)
    stamps = [json.loads((work / f"{s.name}.json").read_text()) for s in plan]
    assert all(s["pid"] == os.getpid() for s in stamps)
    assert [s["start"] for s in stamps] == sorted(s["start"] for s in stamps)


def test_a_side_stage_error_reaches_the_caller_and_the_stage_resumes(tmp_path):
    out = tmp_path / "run"
    (work := tmp_path / "work").mkdir()
    plan = [
        _stage(work, "data"),
        _stage(work, "train_a", side=True, needs=("data",), work=fail),
        _stage(work, "eval_a", needs=("train_a",)),
    ]
    with pytest.raises(ValueError, match="train_a broke on purpose"):
        run_stages(plan, StageRunner(out, log=lambda _: None), jobs=1)
    marker = json.loads((out / "stages" / "train_a.json").read_text())
    assert marker["status"] == "running"  # interrupted: the next run resumes it
    assert not (work / "eval_a.json").exists()
    (work / "fixed").touch()
    runner = StageRunner(out, log=lambda _: None)
    run_stages(plan, runner, jobs=1)
    assert [t.skipped for t in runner.timings] == [True, False, False]


def test_a_stage_may_need_only_stages_before_it_and_a_side_stage_must_pickle():
    late = [Stage("a", "h", print, print, needs=("b",)), Stage("b", "h", print, print)]
    with pytest.raises(ValueError, match=r"stage a needs \['b'\], not earlier in the plan"):
        check_needs(late)
    local = [Stage("a", "h", lambda: None, print, side=True)]
    with pytest.raises(ValueError, match="side stage a cannot go to a side process"):
        check_needs(local)
