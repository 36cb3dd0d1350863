"""``icwm run --dry-run``: the stages it prints are the stages the pipeline would run,
each with inputs, outputs and a cost here and on one GPU; nothing runs or is written."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from icwm.cli import main
from icwm.pipeline import PRESETS
from icwm.pipeline.dryrun import plan_costs
from icwm.pipeline.steps import Layout, plan


@pytest.mark.parametrize(
    "preset", ["tiny", "cpu", "science", "qwen-tiny", "libero-tiny", "libero-cpu", "libero-paper"]
)
def test_dry_run_lists_exactly_the_planned_stages(preset):
    cfg = PRESETS[preset]
    names = [s.name for s in plan(cfg, Layout(Path(cfg.out)))] + ["report"]
    costs = plan_costs(cfg)
    assert [p.name for p in costs] == names
    assert all(p.inputs and p.outputs and p.work for p in costs)
    assert all(p.cpu_s > 0 and p.gpu_s > 0 for p in costs)


def test_cost_model_orders_the_presets():
    total = {p: sum(c.cpu_s for c in plan_costs(PRESETS[p])) for p in PRESETS}
    assert total["libero-tiny"] < 10 * 60 < total["libero-cpu"] < 90 * 60
    gpu = sum(c.gpu_s for c in plan_costs(PRESETS["libero-paper"]))
    assert gpu < total["libero-paper"] / 100  # the paper's run needs a GPU (cluster)


def test_cli_dry_run_prints_every_stage_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "paper"
    main(["run", "--preset", "libero-paper", "--dry-run", "--out", str(out)])
    text = capsys.readouterr().out
    assert not out.exists()
    cfg = dataclasses.replace(PRESETS["libero-paper"], out=str(out))
    for p in plan_costs(cfg):
        assert f". {p.name}\n" in text
    assert text.count("on one GPU") == len(plan_costs(cfg)) + 1  # every stage + the total
    for word in ("libero_10", "qwen", "30000 steps", "14 views x 50"):
        assert word in text, word
