"""Evidence that the model learns to use its context, on the real tabletop (slow).

``icwm run --preset keypoints`` end to end: MuJoCo expert demos of ``reach_red_block`` on
the ``disc`` layout (on the default layout one frame's keypoints reveal the azimuth:
``benchmarks/azimuth_from_one_frame.py``), replayed as perfect keypoints from the 8
training azimuths (``data render``), FAST,
``run_training`` of MV, EXP and ICWM, closed-loop ``run_evaluation`` on all 14 azimuths and
ICWM's ``no_context`` / ``false_context`` ablations. No robot-base keypoint and no proprio,
so a single observation does not reveal the azimuth: MV can only guess the direction, EXP
reads it from the instruction, ICWM must recover it from its clips.

Asserted on the held-out azimuths inside the training range (45, 255, 285, 315), mean
success, with these margins (success-rate points):

- EXP and ICWM at least ``MARGIN_OVER_MV`` above MV;
- ICWM at least ``MARGIN_ABLATION`` above its own ``false_context`` (clips from psi + 180)
  and ``no_context``.

The table for all 6 held-out azimuths is printed (``-s``); the run's report.md has the
seen / unseen tables with intervals. About 25 CPU minutes; ``ICWM_KEYPOINTS_OUT=DIR`` keeps
the run in DIR (an interrupted run resumes there: the stages are cached by their settings).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from icwm.envs.psi import HELDOUT_AZIMUTHS
from icwm.pipeline import PRESETS, run_pipeline
from icwm.pipeline.steps import Layout

INSIDE_RANGE = (45.0, 255.0, 285.0, 315.0)
# The margins. Measured 2026-12-13 (runs/keypoints8, twice with the same numbers:
# the run is seeded): inside-range means MV 0.375, EXP 0.588, ICWM 0.575, ICWM without
# context 0.25, with false context 0.04 -- the margins over MV are only just met, with
# +-11 points at 95 % on each mean (4 azimuths x 20 episodes).
MARGIN_OVER_MV = 0.2
MARGIN_ABLATION = 0.2


def success_by_azimuth(path) -> dict[float, float]:
    hits: dict[float, list[bool]] = defaultdict(list)
    for line in path.read_text().splitlines():
        r = json.loads(line)
        hits[round(r["azimuth_deg"], 3)].append(bool(r["success"]))
    return {az: float(np.mean(v)) for az, v in hits.items()}


@pytest.mark.slow
@pytest.mark.timeout(3600)  # the suite's 900 s stopped it in the third training
def test_exp_and_icwm_beat_mv_and_icwm_uses_its_context(tmp_path):
    out = os.environ.get("ICWM_KEYPOINTS_OUT") or str(tmp_path / "run")
    cfg = dataclasses.replace(PRESETS["keypoints"], out=out)
    run_pipeline(cfg)
    lay = Layout(Path(out))
    rows = {
        "mv": success_by_azimuth(lay.results("mv")),
        "exp": success_by_azimuth(lay.results("exp")),
        "icwm": success_by_azimuth(lay.results("icwm")),
        "icwm no_context": success_by_azimuth(lay.results("icwm", "no_context")),
        "icwm false_context": success_by_azimuth(lay.results("icwm", "false_context")),
    }
    print("\nheld-out success (tabletop reach, keypoints, no proprio)")
    print("variant              " + " ".join(f"{az:>5.0f}" for az in HELDOUT_AZIMUTHS))
    for name, row in rows.items():
        print(f"{name:<20} " + " ".join(f"{row[az]:5.2f}" for az in HELDOUT_AZIMUTHS))
    inside = {name: float(np.mean([row[az] for az in INSIDE_RANGE])) for name, row in rows.items()}
    assert inside["exp"] >= inside["mv"] + MARGIN_OVER_MV, inside
    assert inside["icwm"] >= inside["mv"] + MARGIN_OVER_MV, inside
    assert inside["icwm"] >= inside["icwm false_context"] + MARGIN_ABLATION, inside
    assert inside["icwm"] >= inside["icwm no_context"] + MARGIN_ABLATION, inside
