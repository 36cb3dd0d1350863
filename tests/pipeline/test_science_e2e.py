"""The multi-seed, multi-camera path of the pipeline (the ``science`` preset's shape) on
the tiny preset's sizes: two training seeds, two training camera settings, one camera
shift outside them. Asserts structure and pooling, not success."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import pytest

from icwm.envs.psi import HELDOUT_AZIMUTHS, TRAIN_AZIMUTHS
from icwm.pipeline import PRESETS, run_pipeline
from icwm.pipeline.science import nominal_records, shift_records
from icwm.pipeline.steps import Layout, runs, setting_keys

SETTINGS = ((35.0, 1.3, 45.0), (30.0, 1.4, 45.0))


@pytest.fixture(scope="module")
def science_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("science") / "run"
    tiny = PRESETS["tiny"]
    cfg = dataclasses.replace(
        tiny,
        out=str(out),
        data=dataclasses.replace(tiny.data, camera_settings=SETTINGS),
        train=dataclasses.replace(tiny.train, variants=("mv", "icwm"), seeds=(0, 1)),
        eval=dataclasses.replace(
            tiny.eval,
            ablations=("false_context",),
            shifts=(("elevation_deg", 50.0),),
            shift_azimuths="30,60",
            shift_episodes=1,
        ),
        preset="science-tiny",
    )
    return cfg, Layout(out), run_pipeline(cfg)


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_demos_split_between_camera_settings(science_run):
    cfg, lay, _ = science_run
    from icwm.data.store import EpisodeStore

    store = EpisodeStore(lay.dataset)
    ids = store.episode_ids()
    for k, setting in enumerate(SETTINGS):
        keys = setting_keys(cfg, setting)
        assert len(keys) == len(TRAIN_AZIMUTHS)
        for i, e in enumerate(ids):
            have = keys & set(store.view_keys(e))
            assert have == (keys if i % len(SETTINGS) == k else set()), (e, k)
        assert keys <= set(store.probe_keys("random"))  # every setting has its pools


def test_one_run_per_variant_and_seed(science_run):
    cfg, lay, _ = science_run
    names = [run for _, _, run in runs(cfg)]
    assert names == ["mv_s0", "mv_s1", "icwm_s0", "icwm_s1"]
    for run in names:
        cfg_json = json.loads((lay.run_dir(run) / "config.json").read_text())
        assert cfg_json["seed"] == int(run[-1])
        recs = _records(lay.results(run))
        assert Counter(round(r["azimuth_deg"]) for r in recs) == {
            round(a): cfg.eval.harness.episodes for a in TRAIN_AZIMUTHS + HELDOUT_AZIMUTHS
        }
        shifted = _records(lay.shift_results(run, "elevation_deg", 50.0))
        assert {r["psi"]["camera"]["elevation_deg"] for r in shifted} == {50.0}
        assert sorted(round(r["azimuth_deg"]) for r in shifted) == [30, 60]


def test_seeds_are_pooled_not_collapsed(science_run):
    cfg, lay, report = science_run
    per_seed = nominal_records(cfg, lay)["icwm"]
    assert sorted(per_seed) == [0, 1]
    assert all(len(recs) == 14 * cfg.eval.harness.episodes for recs in per_seed.values())
    assert len(shift_records(cfg, lay, "elevation_deg", 50.0)["mv"][1]) == 2
    text = (lay.root / "analysis_quickstart.md").read_text()
    assert "### Per model, over seeds" in text
    assert "| elevation_deg = 50 |" in text
    # the main table pools both seeds: 2 x 8 seen views x 1 episode = 16 trials
    assert "Targets (issue 17)" in text


def test_shift_inside_the_trained_range_is_refused():
    tiny = PRESETS["tiny"]
    with pytest.raises(ValueError, match="inside the trained range"):
        dataclasses.replace(
            tiny,
            data=dataclasses.replace(tiny.data, camera_settings=SETTINGS),
            eval=dataclasses.replace(tiny.eval, shifts=(("elevation_deg", 32.0),)),
        )
    with pytest.raises(ValueError, match="must include the nominal"):
        dataclasses.replace(
            tiny, data=dataclasses.replace(tiny.data, camera_settings=((30.0, 1.4, 45.0),))
        )
