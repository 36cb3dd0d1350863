"""The pipeline's stages hold the jobs' own configs; old flags keep working for a release."""

import dataclasses
import json

import pytest
import tyro

from icwm import cli
from icwm.pipeline.config import DataStage, EvalStage, PipelineConfig
from icwm.pipeline.jobs import eval_config, probe_config
from icwm.pipeline.layout import Layout
from icwm.pipeline.owned_fields import RENAMED_FLAGS
from icwm.pipeline.presets import PRESETS
from icwm.pipeline.steps import plan
from icwm.registry import rename_flags


def _digests(cfg, tmp_path):
    return {s.name: s.digest for s in plan(cfg, Layout(tmp_path))}


def test_one_value_one_name_from_render_to_probe_and_evaluation(tmp_path):
    base = PRESETS["tiny"]
    render = dataclasses.replace(base.data.render, distance=1.2, fovy_deg=40.0, image_size=72)
    cfg = dataclasses.replace(base, data=dataclasses.replace(base.data, render=render))
    lay = Layout(tmp_path)
    probe = probe_config(cfg, lay)
    assert (probe.distance, probe.fovy_deg, probe.image_size) == (1.2, 40.0, 72)
    ev = eval_config(cfg, lay, "mv")
    assert (ev.distance, ev.fovy_deg) == (1.2, 40.0) and cfg.model_for("mv").image_size == 72
    assert cfg.nominal_camera == (35.0, 1.2, 40.0)


def test_a_speed_field_keeps_every_hash_and_a_result_field_reruns(tmp_path):
    base = PRESETS["tiny"]
    before = _digests(base, tmp_path)
    workers = dataclasses.replace(base.data.render, workers=5)
    fast = dataclasses.replace(base, data=dataclasses.replace(base.data, render=workers))
    assert _digests(fast, tmp_path) == before
    far = dataclasses.replace(base.data.render, distance=1.25)
    moved = _digests(dataclasses.replace(base, data=dataclasses.replace(base.data, render=far)),
                     tmp_path)  # fmt: skip
    changed = {k for k in before if before[k] != moved[k]}
    assert "collect" not in changed and {"render", "probe", "eval_mv", "train_icwm"} <= changed


def test_a_field_the_pipeline_sets_is_refused_with_where_to_set_it():
    probe = dataclasses.replace(DataStage().probe, image_size=80)
    with pytest.raises(ValueError, match=r"data\.probe\.image_size is set by the pipeline.*"
                                         r"data\.render"):  # fmt: skip
        PipelineConfig(data=dataclasses.replace(DataStage(), probe=probe))
    harness = dataclasses.replace(EvalStage().harness, suite="push")
    with pytest.raises(ValueError, match=r"eval\.harness\.suite .*data\.tasks"):
        PipelineConfig(eval=dataclasses.replace(EvalStage(), harness=harness))


def test_old_flags_still_work_with_a_deprecation_message(capsys):
    old = ["--data.train-probes", "7", "--data.camera_distance", "1.2", "--data.episodes", "9"]
    args = rename_flags(old, RENAMED_FLAGS, "icwm run")
    cfg = tyro.cli(PipelineConfig, args=[*args, "--eval.episodes", "2"], default=PRESETS["tiny"])
    assert cfg.data.probe.n_probes == 7 and cfg.data.render.distance == 1.2
    assert cfg.data.collect.episodes == 9 and cfg.eval.harness.episodes == 2
    err = capsys.readouterr().err
    assert "--data.camera_distance is deprecated" in err and "--data.render.distance" in err


def test_the_cli_accepts_an_old_flag_and_the_old_shift_axis(capsys, tmp_path):
    cli.main(["run", "--preset", "tiny", "--data.train-probes", "4", "--dry-run",
              "--out", str(tmp_path / "r")])  # fmt: skip
    out, err = capsys.readouterr()
    assert "of 4 clips" in out and "use --data.probe.n-probes" in err
    stage = EvalStage(shifts=(("camera_distance", 1.0),))
    assert stage.shifts == (("distance", 1.0),) and "deprecated" in capsys.readouterr().err


def test_help_of_run_and_quickstart_lists_the_presets(capsys):
    for command in ("run", "quickstart"):
        with pytest.raises(SystemExit) as e:
            cli.main([command, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "--preset NAME" in out and all(name in out for name in PRESETS)


def test_the_eval_command_keeps_camera_distance_as_an_alias(capsys):
    from icwm.eval.commands import RENAMED_FLAGS as EVAL_RENAMED
    from icwm.eval.config import EvalConfig

    args = rename_flags(["--checkpoint", "r", "--camera-distance", "1.1"], EVAL_RENAMED, "eval")
    assert tyro.cli(EvalConfig, args=args).distance == 1.1
    assert "use --distance" in capsys.readouterr().err


def test_config_json_of_a_run_is_plain_json():
    text = json.dumps(dataclasses.asdict(PRESETS["cpu"]), default=str)
    assert json.loads(text)["tokenizer"]["vocab_size"] == 64
