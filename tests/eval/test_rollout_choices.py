"""Choice sets are Literals defined once: --help lists them, and a bad name is refused
with the valid choices (from the CLI and from Python)."""

import dataclasses
from typing import get_args

import pytest

from icwm import cli
from icwm.envs.probe_targets import ProbeStrategy
from icwm.errors import UserError
from icwm.eval.config import EvalConfig
from icwm.types import Ablation, ContextAblation


def braces(literal) -> str:
    return "{" + ",".join(get_args(literal)) + "}"


def help_text(capsys, monkeypatch, command: str) -> str:
    monkeypatch.setenv("COLUMNS", "250")  # one flag per line in tyro's help
    with pytest.raises(SystemExit) as exit_info:
        cli.main([command, "--help"])
    assert exit_info.value.code in (0, None)
    return capsys.readouterr().out


def test_eval_help_lists_the_literal_choices(capsys, monkeypatch):
    out = help_text(capsys, monkeypatch, "eval")
    assert f"--ablation {braces(Ablation)}" in out
    assert "{none,no_actions,no_images,no_context,false_context}" in out
    assert f"--strategy {braces(ProbeStrategy)}" in out and "{random,xy,z,r}" in out
    assert "--ablation-mode {auto,omit,zero}" in out
    assert "--context-sampling {per_step,per_episode}" in out
    assert "--ray-source {estimate,clips_geometry,truth}" in out


def test_run_help_lists_variants_ablations_layouts_and_model_choices(capsys, monkeypatch):
    out = help_text(capsys, monkeypatch, "run")
    assert f"--eval.ablations [{braces(ContextAblation)}" in out
    assert "--train.variants [{mv,exp,exp_ray,icwm}" in out
    assert "--data.collect.layout {box,disc}" in out
    assert "--train.model.backbone {small,qwen}" in out
    assert "--train.model.small.clip-layout {fused,separate}" in out
    assert "--train.model.obs-mode {rgb,keypoints}" in out
    # TrainStage nests TrainConfig: its flags at the train level, its choices listed
    assert "--train.mixed-precision {no,bf16,fp16}" in out and "--train.steps INT" in out
    assert "--train.data.context-source {segments,probes}" in out


def test_a_bad_ablation_on_the_command_line_names_the_choices(capsys):
    with pytest.raises(SystemExit):
        cli.main(["eval", "--policy", "expert", "--ablation", "sideways"])
    err = capsys.readouterr().err
    assert "sideways" in err
    assert "none, no_actions, no_images, no_context, false_context" in err


def test_a_bad_ablation_or_strategy_in_python_names_the_choices():
    with pytest.raises(UserError, match="unknown ablation 'sideways'; valid: none, no_actions"):
        EvalConfig(policy="expert", ablation="sideways")
    with pytest.raises(UserError, match=r"'spiral'; valid: random, xy, z, r"):
        EvalConfig(policy="expert", strategy="spiral")
    with pytest.raises(UserError, match=r"ray_source.*'oracle'.*estimate, clips_geometry, truth"):
        EvalConfig(policy="expert", ray_source="oracle")


def test_the_pipeline_refuses_a_non_context_ablation_naming_the_valid_ones():
    from icwm.pipeline.config import PipelineConfig

    cfg = PipelineConfig()
    bad = dataclasses.replace(cfg.eval, ablations=("none",))
    with pytest.raises(ValueError, match="valid: no_actions, no_images, no_context, false_context"):
        dataclasses.replace(cfg, eval=bad)


def test_true_rays_rows_get_their_own_name():
    from icwm.eval.harness import run_info

    class Meta:
        def metadata(self):
            return {"variant": "icwm", "n_context": 5, "obs_mode": "rgb", "image_size": 64}

    truth = EvalConfig(checkpoint="ck", ray_source="truth")
    assert run_info(truth, Meta()).model == "icwm_true_rays"
    assert run_info(EvalConfig(checkpoint="ck"), Meta()).model == "icwm"
    labelled = EvalConfig(checkpoint="ck", ray_source="truth", label="oracle")
    assert run_info(labelled, Meta()).model == "oracle"
    turned = EvalConfig(checkpoint="ck", ray_source="truth", ray_truth_azimuth_error_deg=-10)
    assert run_info(turned, Meta()).model == "icwm_true_rays_az-10"


def test_a_turned_true_camera_needs_the_true_rays():
    with pytest.raises(UserError, match="needs ray_source='truth'.*'estimate'"):
        EvalConfig(checkpoint="ck", ray_truth_azimuth_error_deg=10.0)
