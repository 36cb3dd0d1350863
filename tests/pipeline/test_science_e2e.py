"""The multi-seed, multi-camera path of the pipeline (the ``science`` preset's shape) on
the tiny preset's sizes: two training seeds, two training camera settings, one camera
shift outside them. Asserts structure and pooling, not success."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import pytest

from icwm.envs.psi import HELDOUT_AZIMUTHS, TRAIN_AZIMUTHS
from icwm.eval.aggregate import paired_difference
from icwm.pipeline import PRESETS, run_pipeline
from icwm.pipeline.jobs import setting_keys
from icwm.pipeline.layout import Layout, runs
from icwm.pipeline.science import nominal_records, shift_records

SETTINGS = ((35.0, 1.3, 45.0), (30.0, 1.4, 45.0))
OFFSETS = (0.0, 5.0)  # the second setting's rig turned 5 degrees (data.azimuth_offsets)


@pytest.fixture(scope="module")
def science_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("science") / "run"
    tiny = PRESETS["tiny"]
    cfg = dataclasses.replace(
        tiny,
        out=str(out),
        data=dataclasses.replace(tiny.data, camera_settings=SETTINGS, azimuth_offsets=OFFSETS),
        train=dataclasses.replace(tiny.train, variants=("mv", "icwm"), seeds=(0, 1)),
        eval=dataclasses.replace(
            tiny.eval,
            ablations=("false_context",),
            shifts=(("elevation_deg", 50.0),),
            shift_azimuths="30,60",
            shift_episodes=1,
            heldout_episodes=2,  # one more scene at each held-out azimuth
        ),
        preset="science-tiny",
    )
    return cfg, Layout(out), run_pipeline(cfg)


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_demos_split_between_camera_settings(science_run):
    cfg, lay, _ = science_run
    from icwm.data.dataset import stored_psis
    from icwm.data.store import EpisodeStore

    store = EpisodeStore(lay.dataset)
    ids = store.episode_ids()
    psis = stored_psis(store)
    for k, setting in enumerate(SETTINGS):
        keys = setting_keys(cfg, k)
        assert len(keys) == len(TRAIN_AZIMUTHS)
        cams = [psis[key].camera for key in keys]
        assert {(c.elevation_deg, c.distance, c.fovy_deg) for c in cams} == {setting}
        turned = sorted((a + OFFSETS[k]) % 360 for a in TRAIN_AZIMUTHS)
        assert sorted(c.azimuth_deg for c in cams) == pytest.approx(turned)
        for i, e in enumerate(ids):
            have = keys & set(store.view_keys(e))
            assert have == (keys if i % len(SETTINGS) == k else set()), (e, k)
        assert keys <= set(store.probe_keys("random"))  # every setting has its pools


def test_turned_cameras_are_trained_on(science_run):
    """The runs and the encoder read every training camera's views, the turned ones too."""
    cfg, lay, _ = science_run
    from icwm.data.dataset import resolve_views, stored_psis
    from icwm.data.store import EpisodeStore

    psis = stored_psis(EpisodeStore(lay.dataset))
    trained = set(setting_keys(cfg, 0)) | set(setting_keys(cfg, 1))
    for run in ("mv_s0", "icwm_s1"):
        views = json.loads((lay.run_dir(run) / "config.json").read_text())["data"]["views"]
        assert set(resolve_views(views, psis)) == trained
    enc_views = json.loads((lay.encoder / "encoder.json").read_text())["config"]["views"]
    assert set(resolve_views(enc_views, psis)) == trained
    text = (lay.root / "analysis_quickstart.md").read_text()
    assert "(30 deg, 1.4 m, 45 deg, azimuths +5 deg)" in text  # what training saw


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
        more = _records(lay.more_results(run))  # the scenes after the main evaluation's
        assert sorted((round(r["azimuth_deg"]), r["episode"]) for r in more) == [
            (round(a), cfg.eval.harness.episodes) for a in sorted(HELDOUT_AZIMUTHS)
        ]
        shifted = _records(lay.shift_results(run, "elevation_deg", 50.0))
        assert {r["psi"]["camera"]["elevation_deg"] for r in shifted} == {50.0}
        assert sorted(round(r["azimuth_deg"]) for r in shifted) == [30, 60]


def test_seeds_are_pooled_not_collapsed(science_run):
    cfg, lay, report = science_run
    per_seed = nominal_records(cfg, lay)["icwm"]
    assert sorted(per_seed) == [0, 1]
    # the main evaluation's 14 views plus the held-out azimuths' further scenes
    n = 14 * cfg.eval.harness.episodes + 6 * (cfg.eval.heldout_episodes - cfg.eval.harness.episodes)
    assert all(len(recs) == n for recs in per_seed.values())
    assert len(shift_records(cfg, lay, "elevation_deg", 50.0)["mv"][1]) == 2
    text = (lay.root / "analysis_quickstart.md").read_text()
    assert "### Per model, over seeds" in text
    assert "| elevation_deg = 50 |" in text
    # the main table pools both seeds: 2 x 8 seen views x 1 episode = 16 trials
    assert "Targets (issue 17)" in text
    # target 1 carries the paired difference over the scenes both models met
    recs = nominal_records(cfg, lay)
    every = {m: [r for rs in recs[m].values() for r in rs] for m in ("icwm", "mv")}
    d = paired_difference(every["icwm"], every["mv"], "unseen")
    pooled = {m: [r.success for rs in recs[m].values() for r in rs if r.split == "unseen"]
              for m in ("icwm", "mv")}  # fmt: skip
    rate = {m: sum(v) / len(v) for m, v in pooled.items()}
    assert d.diff == pytest.approx(rate["icwm"] - rate["mv"])
    assert (d.cells, d.runs) == (6 * cfg.eval.heldout_episodes, (2, 2))
    assert f"ICWM - MV {d.pct_ci()} points (95 % bootstrap over the {d.cells} scenes" in text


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


@pytest.mark.parametrize(
    ("offsets", "message"),
    [
        ((0.0,), "has 1 values; give one per camera setting"),
        ((3.0, 0.0), "the nominal setting .* must be 0"),
        # 30 + 12 = 42 deg lies 3 deg from the held-out 45
        ((0.0, 12.0), "training camera at 42 deg, 3 deg from a held-out azimuth"),
    ],
)
def test_bad_azimuth_offsets_are_refused(offsets, message):
    from icwm.errors import UserError

    tiny = PRESETS["tiny"]
    with pytest.raises(UserError, match=message):
        dataclasses.replace(
            tiny,
            data=dataclasses.replace(tiny.data, camera_settings=SETTINGS, azimuth_offsets=offsets),
        )


def test_unturned_settings_keep_their_stage_hashes(tmp_path):
    """Offsets of 0 render, probe and train exactly as before the option existed."""
    from icwm.pipeline.jobs import probe_config, render_config, train_config
    from icwm.pipeline.steps import plan

    tiny = PRESETS["tiny"]
    plain = dataclasses.replace(tiny, data=dataclasses.replace(tiny.data, camera_settings=SETTINGS))
    zeros = dataclasses.replace(plain, data=dataclasses.replace(plain.data, azimuth_offsets=(0, 0)))
    lay = Layout(tmp_path)
    assert [s.digest for s in plan(plain, lay)] == [s.digest for s in plan(zeros, lay)]
    assert render_config(zeros, lay, 1).azimuths == probe_config(zeros, lay, 1).azimuths == "train"
    assert train_config(zeros, lay, "icwm").data.views == "train"
    turned = dataclasses.replace(
        plain, data=dataclasses.replace(plain.data, azimuth_offsets=(0, 5))
    )
    assert render_config(turned, lay, 0).azimuths == "train"
    assert render_config(turned, lay, 1).azimuths == "35,65,95,125,245,275,305,335"


def _views_and_pools(store):
    views = {e: sorted(p.name for p in (store.episode_dir(e) / "views").glob("*")) for e in
             store.episode_ids()}  # fmt: skip
    return views, sorted(p.name for p in (store.root / "probes" / "random").glob("*"))


@pytest.mark.parametrize("keys", [None, {"k0", "k1"}])
def test_redone_stages_clear_only_their_own_outputs(tmp_path, keys):
    """Redoing a setting's render drops every view of its demos (not only the new keys: an
    old view left behind would still be read by an azimuth split such as ``train``) and no
    pool; redoing a probe stage, which follows its render, drops pools and no view."""
    from icwm.data.store import EpisodeStore
    from icwm.pipeline.steps import _clear_pools, _clear_views

    store = EpisodeStore(tmp_path / "ds", create=True)
    for i in range(4):
        store.view_dir(f"ep{i}", f"k{i % 2}").mkdir(parents=True)
    for k in ("k0", "k1", "k2"):
        store.probe_dir("random", k).mkdir(parents=True)
    _clear_pools(store.root, keys)()
    views, pools = _views_and_pools(store)
    assert views == {"ep0": ["k0"], "ep1": ["k1"], "ep2": ["k0"], "ep3": ["k1"]}
    assert pools == ([] if keys is None else ["k2"])
    store.view_dir("ep1", "k0").mkdir()  # ep1 was rendered at another camera once
    _clear_views(store.root, keys and {"k1"}, slice(1, None, 2))()
    views, _ = _views_and_pools(store)
    if keys is None:
        assert views == {"ep0": [], "ep1": [], "ep2": [], "ep3": []}
    else:
        assert views == {"ep0": ["k0"], "ep1": [], "ep2": ["k0"], "ep3": []}


# The flags docs/science.md and the README give for the camera-estimate recipe.
SCIENCE_CAMERA_FLAGS = [
    "--data.azimuth-offsets", "0", "-7", "7", "3.5", "-3.5",
    "--train.model.small.ray-estimate",
    "--train.model.small.ray-estimate-form", "camera",
    "--train.model.small.ray-policy-input", "noisy_camera",
    "--train.model.small.ray-truth-noise", "0.05",
]  # fmt: skip


def test_science_camera_preset_is_the_documented_recipe(tmp_path):
    """``--preset science-camera`` plans exactly the stages of ``--preset science`` plus
    the recipe's flags (so the runs measured with the flags are the preset's), and turns
    only the rigs of the non-nominal settings."""
    import tyro

    from icwm.pipeline.config import PipelineConfig
    from icwm.pipeline.steps import plan

    preset = dataclasses.replace(PRESETS["science-camera"], out=str(tmp_path))
    flags = tyro.cli(
        PipelineConfig,
        args=[*SCIENCE_CAMERA_FLAGS, "--out", str(tmp_path)],
        default=PRESETS["science"],
    )
    lay = Layout(tmp_path)
    camera = plan(preset, lay)
    assert [s.digest for s in camera] == [s.digest for s in plan(flags, lay)]
    plain = dataclasses.replace(PRESETS["science"], out=str(tmp_path))
    science = [s.digest for s in plan(plain, lay)]
    # the collect stage and the nominal setting's render are shared; everything the
    # turned rigs or the recipe touch is not
    assert camera[0].digest == science[0] and camera[1].digest == science[1]
    assert all(s.digest not in science for s in camera if s.name.startswith("train_"))
    small = preset.train.model.small
    assert (small.ray_estimate, small.ray_estimate_form, small.ray_policy_input) == (
        True, "camera", "noisy_camera",
    )  # fmt: skip
