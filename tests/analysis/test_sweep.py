"""``icwm analyze sweep`` on the scripted expert: one condition per (model, seed, axis,
value), the right camera / morphology per condition, tables, figures, resume."""

from __future__ import annotations

import dataclasses
import json

import pytest

from icwm.analysis.sweep import SweepConfig, condition, sweep
from icwm.eval.backend import Perturbation, PerturbedBackend, TabletopBackend


def test_conditions_move_one_axis_each():
    cfg = SweepConfig(models=("m=a,b",), elevations=(20,), distances=(1.6,), link_scales=(0.8,),
                      layout="box")  # fmt: skip
    e = condition(cfg, "a", "m#0", "elevation", 20.0)
    # the other axes stay open: the harness fills in the checkpoint's training camera
    assert (e.elevation_deg, e.distance, e.fovy_deg, e.azimuths) == (20, None, None, "train")
    d = condition(cfg, "a", "m#0", "distance", 1.6)
    assert (d.elevation_deg, d.distance) == (None, 1.6)
    assert (d.suite, d.n_probes, d.execute_steps) == ("", None, None)
    nominal = dataclasses.replace(cfg, elevation_deg=35.0)
    assert condition(nominal, "a", "m#0", "distance", 1.6).elevation_deg == 35.0
    a = condition(cfg, "b", "m#1", "azimuth", 135.0)
    assert a.azimuths == "135" and a.checkpoint == "b" and a.label == "m#1@azimuth=135"
    links = condition(cfg, "a", "m#0", "link_scale", 0.8).backend
    assert links == PerturbedBackend(perturbation=Perturbation(link_scale=0.8))
    assert e.backend == TabletopBackend("box")
    assert set(cfg.axes()) == {"azimuth", "elevation", "distance", "fov", "link_scale"}
    assert cfg.model_runs() == {"m": ["a", "b"]}


@pytest.mark.parametrize(
    "kwargs, match",
    [({}, "--models is required"), ({"models": ("nolabel",)}, "label=run_dir"),
     ({"models": ("m=x",), "layout": "disc", "spacers_mm": (20,)}, "box-layout")],
)  # fmt: skip
def test_bad_sweeps_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SweepConfig(**kwargs)


def test_expert_sweep_writes_tables_and_figures(tmp_path):
    cfg = SweepConfig(
        models=("expert=expert,expert",), out_dir=str(tmp_path), azimuths=(30, 135),
        elevations=(20,), distances=(), fovs=(), link_scales=(0.8,), at_azimuths="60",
        episodes=1, workers=1,
    )  # fmt: skip
    path = sweep(cfg)
    text = path.read_text()
    for axis in ("azimuth", "elevation", "link_scale"):
        assert (tmp_path / f"sweep_{axis}.png").stat().st_size > 0
        assert (tmp_path / f"sweep_{axis}.csv").is_file()
    assert "### camera elevation (deg)" in text and "| 135 |" in text
    recs = [json.loads(x) for x in (tmp_path / "results.jsonl").read_text().splitlines()]
    # 2 "seeds" x (2 azimuths + 1 elevation + 1 link scale) x 1 episode
    assert len(recs) == 8
    elev = [r for r in recs if "@elevation=20" in r["model"]]
    assert {r["psi"]["camera"]["elevation_deg"] for r in elev} == {20.0}
    assert {r["azimuth_deg"] for r in elev} == {60.0}
    # (the records' psi is the harness's camera; the perturbed backend sets the morphology,
    # which test_conditions_move_one_axis_each checks)
    assert sum("@link_scale=0.8" in r["model"] for r in recs) == 2
    sweep(cfg)  # a rerun resumes: nothing is evaluated twice
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 8
