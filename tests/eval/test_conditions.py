"""Evaluation defaults to the checkpoint's training conditions; explicit mismatches are
errors unless overridden, and every override is recorded."""

import json
import warnings
from pathlib import Path

import pytest
import torch

from icwm.eval.backend import TabletopBackend
from icwm.eval.conditions import (
    ConditionsMismatch,
    conditions_path,
    recorded_conditions,
    resolve_conditions,
)
from icwm.eval.config import EvalConfig
from icwm.eval.harness import run_evaluation
from icwm.eval.results import ResultStore
from icwm.train.conditions import CONDITIONS_FILE, FORMAT

RECORDED = {
    "format": FORMAT, "env": "tabletop", "tasks": "reach_red_block", "layout": "disc",
    "obs_mode": "keypoints", "image_size": 64, "elevation_deg": 30.0, "camera_distance": 1.2,
    "fovy_deg": 50.0, "execute_steps": 2, "n_probes": 4,
}  # fmt: skip


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from support.policy_toys import write_checkpoint

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("cond")
    new, old = write_checkpoint(root / "new"), write_checkpoint(root / "old")
    (new / CONDITIONS_FILE).write_text(json.dumps(RECORDED))
    return {"new": str(new), "old": str(old)}


def test_unset_fields_take_the_recorded_conditions(runs):
    cfg, res = resolve_conditions(EvalConfig(checkpoint=runs["new"]))
    assert cfg.suite == "reach_red_block" and cfg.backend == TabletopBackend("disc")
    assert (cfg.execute_steps, cfg.n_probes, cfg.elevation_deg, cfg.fovy_deg) == (2, 4, 30, 50)
    assert res.overrides == () and set(res.source.values()) == {"recorded"}
    # a checkpoint directory inside the run reads the run's conditions
    step = next(Path(runs["new"], "checkpoints").glob("step_*"))
    assert recorded_conditions(step)[0]["suite"] == "reach_red_block"


def test_an_explicit_mismatch_names_both_values(runs):
    with pytest.raises(ConditionsMismatch) as e:
        resolve_conditions(EvalConfig(checkpoint=runs["new"], suite="reach", n_probes=20))
    msg = str(e.value)
    assert "--suite 'reach' (trained with 'reach_red_block')" in msg
    assert "--n-probes 20 (trained with 4)" in msg and "--allow-overrides" in msg
    # the same value given explicitly is no mismatch
    cfg, res = resolve_conditions(EvalConfig(checkpoint=runs["new"], suite="reach_red_block"))
    assert res.source["suite"] == "given" and res.overrides == ()


def test_a_speed_only_backend_field_is_no_mismatch(runs):
    """--backend.no-lazy-images renders every step: the same episodes, so no override;
    the given backend (with its setting) is the one used. Another layout still is one."""
    eager = TabletopBackend("disc", lazy_images=False)
    cfg, res = resolve_conditions(EvalConfig(checkpoint=runs["new"], backend=eager))
    assert cfg.backend.lazy_images is False and res.overrides == ()
    box = TabletopBackend("box", lazy_images=False)
    with pytest.raises(ConditionsMismatch, match="--backend"):
        resolve_conditions(EvalConfig(checkpoint=runs["new"], backend=box))


def test_allow_overrides_uses_and_lists_them(runs):
    given = EvalConfig(checkpoint=runs["new"], suite="reach", execute_steps=0,
                       allow_overrides=True)  # fmt: skip
    cfg, res = resolve_conditions(given)
    assert (cfg.suite, cfg.execute_steps, cfg.n_probes) == ("reach", 0, 4)
    assert set(res.overrides) == {("suite", "reach_red_block", "reach"), ("execute_steps", 2, 0)}
    assert "overridden: suite (trained 'reach_red_block', used 'reach')" in res.describe()


def test_a_camera_move_needs_no_flag_but_is_listed(runs):
    cfg, res = resolve_conditions(EvalConfig(checkpoint=runs["new"], elevation_deg=45.0))
    assert cfg.elevation_deg == 45.0 and res.overrides == (("elevation_deg", 30.0, 45.0),)


def test_an_older_checkpoint_falls_back_to_the_defaults_with_a_warning(runs):
    with pytest.warns(UserWarning, match="recorded no training conditions") as w:
        cfg, res = resolve_conditions(EvalConfig(checkpoint=runs["old"]))
    assert "current defaults for" in str(w[0].message) and "'suite'" in str(w[0].message)
    assert (cfg.suite, cfg.n_probes, cfg.execute_steps) == ("reach", 20, 0)
    assert cfg.backend == TabletopBackend() and res.source["suite"] == "default"
    assert res.source["obs_mode"] == "inferred" and cfg.obs_mode == "keypoints"
    # anything explicit goes: there is nothing recorded to contradict
    cfg, res = resolve_conditions(EvalConfig(checkpoint=runs["old"], suite="reach_blue_block"))
    assert cfg.suite == "reach_blue_block" and res.overrides == ()


def test_the_harness_runs_under_them_and_records_them(runs, tmp_path):
    out = tmp_path / "r.jsonl"
    cfg = EvalConfig(checkpoint=runs["new"], azimuths="30", episodes=1, max_steps=3,
                     workers=1, label="toy", out=str(out))  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # recorded conditions: no fallback warning
        recs = ResultStore(run_evaluation(cfg, show_progress=False)).records()
    assert [r.task for r in recs] == ["reach_red_block"]
    assert recs[0].psi["camera"]["elevation_deg"] == 30.0
    saved = json.loads(conditions_path(out).read_text())["toy"]
    assert saved["values"]["n_probes"] == 4 and saved["overrides"] == []


def test_an_in_memory_policy_needs_no_checkpoint_on_disk(tmp_path):
    cfg = EvalConfig(checkpoint="(in-memory)", out=str(tmp_path / "r.jsonl"))
    with pytest.raises(Exception, match="neither a checkpoint"):
        resolve_conditions(cfg)
    cfg, res = resolve_conditions(cfg, in_memory=True)
    assert cfg.suite == "reach" and set(res.source.values()) == {"default"}
