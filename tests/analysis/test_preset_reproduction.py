"""An analysis on a checkpoint that succeeds reproduces its preset's own evaluation (slow).

``icwm run --preset keypoints`` (ICWM only, no ablations, 10 episodes per view) trains a
model that reaches the red block from unseen azimuths about half the time; its eval stage
evaluates it under the preset's conditions (task ``reach_red_block``, the disc layout,
2 executed steps per chunk, 20 probes). ``icwm analyze probing`` is then given nothing but
the checkpoint, the held-out azimuths and the episode count: its ICWM (random) condition
must come out within the 95 % interval of the preset's own held-out success (and the
other way round). Before analyses read the checkpoint's conditions they evaluated on the
four-task suite ``reach`` and the box layout, about 11 % against the preset's ~54 %.

About 30 CPU minutes on an idle 2-core machine; ``ICWM_KEYPOINTS_ICWM_OUT=DIR`` keeps (and
reuses: stages are cached by their settings) the run in DIR.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest

from icwm import cli
from icwm.envs.psi import HELDOUT_AZIMUTHS
from icwm.eval.results import ResultStore
from icwm.eval.stats import rate
from icwm.pipeline import PRESETS, run_pipeline
from icwm.pipeline.steps import Layout


def preset_config(out: str):
    """The keypoints preset cut to what the test needs (the ICWM run, 10 episodes)."""
    kp = PRESETS["keypoints"]
    return dataclasses.replace(
        kp, out=out, train=dataclasses.replace(kp.train, variants=("icwm",)),
        eval=dataclasses.replace(
            kp.eval, ablations=(), harness=dataclasses.replace(kp.eval.harness, episodes=10)
        ),
    )  # fmt: skip


def heldout_rate(records):
    held = {round(a, 6) for a in HELDOUT_AZIMUTHS}
    mine = [r for r in records if round(r.azimuth_deg % 360, 6) in held]
    return rate(sum(r.success for r in mine), len(mine))


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_probing_analysis_reproduces_the_keypoints_presets_evaluation(tmp_path):
    out = os.environ.get("ICWM_KEYPOINTS_ICWM_OUT") or str(tmp_path / "run")
    cfg = preset_config(out)
    run_pipeline(cfg)
    lay = Layout(Path(out))
    preset = heldout_rate(ResultStore(lay.results("icwm")).records())
    assert preset.trials == 10 * len(HELDOUT_AZIMUTHS)
    assert preset.rate > 0.25, f"the preset's model did not learn: {preset.pct_ci()}"

    an = tmp_path / "analysis"
    cli.main(["analyze", "probing", "--icwm", str(lay.run_dir("icwm")), "--out-dir", str(an),
              "--strategies", "random", "--eval.azimuths", "heldout", "--eval.episodes",
              "10", "--eval.workers", "2"])  # fmt: skip
    recs = [r for r in ResultStore(an / "results.jsonl").records() if r.model == "icwm@random"]
    assert {r.task for r in recs} == {"reach_red_block"}
    analysis = heldout_rate(recs)
    assert analysis.trials == preset.trials
    assert preset.low <= analysis.rate <= preset.high, (analysis.pct_ci(), preset.pct_ci())
    assert analysis.low <= preset.rate <= analysis.high, (analysis.pct_ci(), preset.pct_ci())
    md = (an / "analysis_probing.md").read_text()
    assert "TabletopBackend(layout='disc')" in md and "overridden" not in md
