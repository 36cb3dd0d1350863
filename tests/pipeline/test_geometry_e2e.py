"""``train.tcp_detector_steps`` (the science-geometry preset's addition) end to end on the
tiny preset's sizes: the run's probe pools are recorded again with keypoints (the same
clips), a TCP detector trains on them, every icwm checkpoint is evaluated a second time
as icwm_geo through its clips' geometry, and the report shows it beside icwm. Asserts
structure, not success."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from icwm.data.store import EpisodeStore
from icwm.errors import UserError
from icwm.pipeline import PRESETS, run_pipeline
from icwm.pipeline.layout import GEO_MODEL, Layout
from icwm.pipeline.science import nominal_records
from icwm.pipeline.steps import plan


def _tiny(out, **train):
    tiny = PRESETS["tiny"]
    model = tiny.train.model.with_small(
        ray_estimate=True, ray_estimate_form="camera", ray_policy_input="noisy_camera"
    )
    return dataclasses.replace(
        tiny,
        out=str(out),
        train=tiny.train.replace(variants=("mv", "icwm"), model=model, **train),
        eval=dataclasses.replace(
            tiny.eval,
            ablations=("no_context",),
            shifts=(("elevation_deg", 50.0),),
            shift_azimuths="30",
            shift_episodes=1,
        ),  # fmt: skip
        preset="geometry-tiny",
    )


def _changed_stages(base, cfg, lay: Layout) -> set[str]:
    """The stages whose digest ``cfg`` changes from ``base`` (both plan the same stages)."""
    before = {s.name: s.digest for s in plan(base, lay)}
    after = {s.name: s.digest for s in plan(cfg, lay)}
    assert set(before) == set(after)
    return {name for name in after if after[name] != before[name]}


@pytest.fixture(scope="module")
def geometry_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("geometry") / "run"
    # one torch thread, not the test process's current count (which other tests may set):
    # the side-process run below is compared with this one to the bit
    cfg = _tiny(out, tcp_detector_steps=3, threads=1)
    return cfg, Layout(out), run_pipeline(cfg)


def test_the_detector_reads_the_runs_own_clips_with_their_keypoints(geometry_run):
    _, lay, _ = geometry_run
    own, again = EpisodeStore(lay.dataset), EpisodeStore(lay.tcp_probes)
    keys = own.probe_keys("random")
    assert keys and again.probe_keys("random") == keys
    for key in keys:
        a, b = own.read_probes("random", key, "rgb"), again.read_probes("random", key, "rgb")
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.start_obs, b.start_obs)
        assert again.read_probes("random", key, "keypoints").start_obs.shape[-1] == 2
    meta = json.loads((lay.tcp_detector / "tcp_detector.json").read_text())
    assert meta["probe_frames"] == 2 * sum(len(own.read_probes("random", k).actions) for k in keys)


def test_icwm_is_evaluated_again_through_its_clips_geometry(geometry_run):
    cfg, lay, _ = geometry_run
    plain = [json.loads(x) for x in lay.results("icwm").read_text().splitlines()]
    geo = [json.loads(x) for x in lay.results("icwm_clips_geometry").read_text().splitlines()]
    assert {r["model"] for r in geo} == {GEO_MODEL} and {r["model"] for r in plain} == {"icwm"}
    assert len(geo) == len(plain)
    assert lay.results("icwm_clips_geometry", "no_context").exists()
    assert lay.shift_results("icwm_clips_geometry", "elevation_deg", 50.0).exists()
    assert set(nominal_records(cfg, lay)) == {"mv", "icwm", GEO_MODEL}
    text = (lay.root / "analysis_quickstart.md").read_text()
    assert f"| {GEO_MODEL} |" in text and f"| {GEO_MODEL} no context |" in text
    assert f"{GEO_MODEL}:" in text  # its own targets, beside icwm's


def test_the_plain_stages_keep_their_hashes(tmp_path):
    with_geo = plan(_tiny(tmp_path, tcp_detector_steps=3), Layout(tmp_path))
    without = {s.name: s.digest for s in plan(_tiny(tmp_path), Layout(tmp_path))}
    extra = [s.name for s in with_geo if s.name not in without]
    assert all(s.digest == without[s.name] for s in with_geo if s.name in without)
    assert extra[0] == "tcp_probes" and "tcp_detector" in extra
    assert "eval_icwm_clips_geometry" in extra
    assert "ablation_icwm_clips_geometry_no_context" in extra


@pytest.mark.parametrize(
    "change, missing",
    [
        ({"variants": ("mv",)}, "icwm in train.variants"),
        ({"model": PRESETS["tiny"].train.model}, "ray_estimate_form camera"),
    ],
)
def test_the_geometry_needs_an_icwm_camera_estimate(tmp_path, change, missing):
    cfg = _tiny(tmp_path)
    with pytest.raises(UserError, match=f"missing: .*{missing}"):
        dataclasses.replace(cfg, train=cfg.train.replace(tcp_detector_steps=3, **change),
                            eval=dataclasses.replace(cfg.eval, ablations=()))  # fmt: skip


def test_how_icwm_geo_reads_its_clips_reaches_only_its_own_stages(tmp_path):
    from icwm.pipeline.jobs import eval_config

    base = _tiny(tmp_path, tcp_detector_steps=3)
    cfg = dataclasses.replace(
        base, eval=dataclasses.replace(base.eval, icwm_geo_reads="camera", icwm_geo_clips="pool")
    )
    lay = Layout(tmp_path)
    geo = eval_config(cfg, lay, "icwm", run="icwm", geometry=True)
    assert (geo.geometry_reads, geo.geometry_clips) == ("camera", "pool")
    assert eval_config(cfg, lay, "icwm", run="icwm").ray_source == "estimate"
    changed = _changed_stages(base, cfg, lay)
    assert changed and all("clips_geometry" in name for name in changed)
    with pytest.raises(UserError, match="train.tcp_detector_steps"):
        dataclasses.replace(_tiny(tmp_path), eval=cfg.eval)


def test_side_processes_give_the_run_one_process_gives(geometry_run, tmp_path):
    """--train.jobs 2: the trainings and the detector in side processes, the same
    checkpoints to the bit and the same episodes as the one-process run."""
    cfg, lay, _ = geometry_run
    side = dataclasses.replace(cfg, out=str(tmp_path / "side"), train=cfg.train.replace(jobs=2))
    run_pipeline(side)
    other = Layout(tmp_path / "side")

    def episodes(path):
        rows = [json.loads(x) for x in path.read_text().splitlines()]
        return [{k: v for k, v in r.items() if k not in ("wall_s", "checkpoint")} for r in rows]

    files = sorted(p.relative_to(lay.root) for p in (lay.root / "results").rglob("*.jsonl"))
    assert len(files) >= 8
    for rel in files:
        assert episodes(lay.root / rel) == episodes(other.root / rel), rel
    weights = sorted(p.relative_to(lay.root) for p in lay.root.rglob("*.safetensors"))
    assert any("tcp_detector" in str(p) for p in weights) and len(weights) >= 4
    for rel in weights:
        assert (lay.root / rel).read_bytes() == (other.root / rel).read_bytes(), rel
    times = (other.root / "analysis_quickstart.md").read_text()
    assert "with --train.jobs 2 the trainings and the TCP detector ran in side processes" in times


def test_plain_icwm_main_only_leaves_the_ablations_and_shifts_to_icwm_geo(tmp_path):
    base = _tiny(tmp_path, tcp_detector_steps=3)
    main = dataclasses.replace(base, eval=dataclasses.replace(base.eval, icwm_plain_evals="main"))
    lay = Layout(tmp_path)
    every = {s.name: s.digest for s in plan(base, lay)}
    fewer = {s.name: s.digest for s in plan(main, lay)}
    assert set(every) - set(fewer) == {"ablation_no_context", "shift_icwm@elevation_deg=50"}
    assert all(every[name] == digest for name, digest in fewer.items())  # the same stages
    assert "eval_icwm" in fewer and "ablation_icwm_clips_geometry_no_context" in fewer
    with pytest.raises(UserError, match="icwm_plain_evals 'main'.*tcp_detector_steps"):
        dataclasses.replace(_tiny(tmp_path), eval=main.eval)


def test_the_detector_zoom_changes_the_detector_and_icwm_geo_stages_only(tmp_path):
    base = _tiny(tmp_path, tcp_detector_steps=3)
    zoomed = _tiny(tmp_path, tcp_detector_steps=3, tcp_detector_zoom=1.25)
    lay = Layout(tmp_path)
    changed = _changed_stages(base, zoomed, lay)
    assert "tcp_detector" in changed and changed - {"tcp_detector"}
    assert all("clips_geometry" in name or name == "tcp_detector" for name in changed), changed
    for bad, steps in ((0.8, 3), (1.25, 0)):
        with pytest.raises(UserError, match="tcp_detector_zoom"):
            _tiny(tmp_path, tcp_detector_steps=steps, tcp_detector_zoom=bad)


def test_the_outlier_factor_reaches_icwm_geo_stages_only(tmp_path):
    from icwm.pipeline.jobs import eval_config

    base = _tiny(tmp_path, tcp_detector_steps=3)
    cfg = dataclasses.replace(base, eval=dataclasses.replace(base.eval, icwm_geo_outliers=3.0))
    lay = Layout(tmp_path)
    assert eval_config(cfg, lay, "icwm", run="icwm", geometry=True).geometry_outliers == 3.0
    assert eval_config(cfg, lay, "icwm", run="icwm").geometry_outliers == 0.0
    changed = _changed_stages(base, cfg, lay)
    assert changed and all("clips_geometry" in name for name in changed)
    with pytest.raises(UserError, match="icwm_geo_outliers"):
        dataclasses.replace(_tiny(tmp_path), eval=cfg.eval)
    with pytest.raises(UserError, match="icwm_geo_outliers -1"):
        dataclasses.replace(base, eval=dataclasses.replace(base.eval, icwm_geo_outliers=-1.0))
