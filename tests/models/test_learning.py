"""Evidence that the model learns to use its context (slow: ~8 CPU minutes per variant).

Synthetic ``reach`` in keypoints mode (``icwm.train.synthetic``: the tabletop's orbit-camera
geometry without MuJoCo), no base keypoint and no proprio, so a single observation does not
reveal the azimuth. MV, EXP and ICWM train on the 8 training azimuths; closed-loop success
is measured on the held-out ones. Asserted on the held-out azimuths inside the training
range (45, 255, 285, 315), with these margins (success-rate points):

- EXP and ICWM at least ``MARGIN_OVER_MV`` above MV (MV can only guess the direction);
- ICWM at least ``MARGIN_ABLATION`` above its own ``false_context`` (clips from psi + 180)
  and ``no_context`` ablations (the context is what it uses).

The table for all 6 held-out azimuths is printed (run with ``-s``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icwm.envs.psi import HELDOUT_AZIMUTHS, TRAIN_AZIMUTHS
from icwm.models import ModelConfig, build_model
from icwm.models.config import SmallBackboneConfig
from icwm.train.synthetic import SyntheticReach, UniformTokenizer, rollout_success, train_quick

INSIDE_RANGE = (45.0, 255.0, 285.0, 315.0)
# Measured with exactly these settings (1 thread; ~8 min per variant at load ~5), mean
# success on the inside-range azimuths: MV 0.14, EXP 0.50, fused ICWM 0.41, its no_context
# 0.02, false_context 0.00. EXP and ICWM are still improving at 700 steps (their loss
# leaves MV's plateau at ~250 / ~350 steps); success needs the ee within 2 cm, so it lags
# the action cosine (EXP 0.98, ICWM 0.94). The separate (paper) layout stays on MV's
# plateau for all 700 steps, so it is not asserted here.
MARGIN_OVER_MV = 0.2
MARGIN_ABLATION = 0.3
# EXP leaves the no-information plateau after ~250 steps, fused ICWM after ~350 (batch 256);
# an MLP given the angle needs ~50k samples too: reading psi is the slow part.
STEPS, BATCH, LR = 700, 256, 2e-3
EPISODES = 40

# One target (no colour selection), per-axis clipped expert: the viewpoint is the only
# thing to identify. The scene is well posed (targets on the table, the ee's shadow).
ENV = SyntheticReach(n_context=5, chunk=1, n_targets=1, expert_clip="box")
TOKENIZER = UniformTokenizer(chunk=1)
CFG = ModelConfig(
    n_keypoints=ENV.n_keypoints,
    n_context=5,
    chunk=1,
    max_action_tokens=7,
    small=SmallBackboneConfig(
        d_model=64,
        n_layer=2,
        n_head=4,
        keypoint_hidden=64,
        keypoint_tokens=True,
        keypoint_frequencies=4,
        max_instruction_words=8,
    ),
)


def trained(variant: str, layout: str = "fused"):
    torch.manual_seed(0)
    cfg = ModelConfig(**{**CFG.__dict__, "variant": variant, "clip_layout": layout})
    model = build_model(cfg, TOKENIZER)
    losses = train_quick(model, ENV, TRAIN_AZIMUTHS, STEPS, BATCH, LR, seed=0)
    return model, losses


@pytest.mark.slow
def test_exp_and_icwm_beat_mv_and_icwm_uses_its_context():
    torch.set_num_threads(1)
    rows: dict[str, dict[float, float]] = {}
    for variant in ("mv", "exp", "icwm"):
        model, _ = trained(variant)
        ablations = ("none", "no_context", "false_context") if variant == "icwm" else ("none",)
        for ablation in ablations:
            name = variant if ablation == "none" else f"icwm {ablation}"
            rows[name] = {
                az: rollout_success(model, ENV, az, EPISODES, ablation, seed=1)
                for az in HELDOUT_AZIMUTHS
            }
    print("\nheld-out success (synthetic reach, keypoints, no proprio)")
    print("variant              " + " ".join(f"{az:>5.0f}" for az in HELDOUT_AZIMUTHS))
    for name, row in rows.items():
        print(f"{name:<20} " + " ".join(f"{row[az]:5.2f}" for az in HELDOUT_AZIMUTHS))
    inside = {name: float(np.mean([row[az] for az in INSIDE_RANGE])) for name, row in rows.items()}
    assert inside["exp"] >= inside["mv"] + MARGIN_OVER_MV, inside
    assert inside["icwm"] >= inside["mv"] + MARGIN_OVER_MV, inside
    assert inside["icwm"] >= inside["icwm false_context"] + MARGIN_ABLATION, inside
    assert inside["icwm"] >= inside["icwm no_context"] + MARGIN_ABLATION, inside
