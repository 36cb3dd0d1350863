"""StageRunner and the stage plan: skip when done, clear and rerun on a changed hash,
resume (without clearing) after an interruption; hashes chain downstream."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import tyro

from icwm import cli
from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.jobs import encoder_config
from icwm.pipeline.layout import Layout
from icwm.pipeline.presets import PRESETS
from icwm.pipeline.stages import StageRunner
from icwm.pipeline.steps import plan


class Recorder:
    def __init__(self):
        self.calls: list[str] = []

    def work(self, tag: str, fail: bool = False):
        def fn():
            self.calls.append(f"work {tag}")
            if fail:
                raise KeyboardInterrupt  # as if the user pressed Ctrl-C mid-stage

        return fn

    def clear(self, tag: str):
        return lambda: self.calls.append(f"clear {tag}")


def test_done_stage_is_skipped_and_changed_hash_clears_then_reruns(tmp_path):
    rec = Recorder()
    quiet = StageRunner(tmp_path, log=lambda _: None)
    quiet.run("a", "h1", rec.work("a"), rec.clear("a"))
    assert json.loads((tmp_path / "stages" / "a.json").read_text())["status"] == "done"
    quiet.run("a", "h1", rec.work("a"), rec.clear("a"))
    assert rec.calls == ["work a"] and quiet.timings[-1].skipped
    quiet.run("a", "h2", rec.work("a"), rec.clear("a"))
    assert rec.calls == ["work a", "clear a", "work a"] and not quiet.timings[-1].skipped
    forced = StageRunner(tmp_path, force=True, log=lambda _: None)
    forced.run("a", "h2", rec.work("a"), rec.clear("a"))
    assert rec.calls[-2:] == ["clear a", "work a"]


def test_a_stage_done_under_its_legacy_hash_is_kept_and_takes_the_new_one(tmp_path):
    rec, logs = Recorder(), []
    runner = StageRunner(tmp_path, log=logs.append)
    runner.run("a", "old", rec.work("a"), rec.clear("a"))
    runner.run("a", "new", rec.work("a"), rec.clear("a"), legacy_digest="old")
    assert rec.calls == ["work a"] and "kept" in logs[-2]
    assert json.loads((tmp_path / "stages" / "a.json").read_text())["hash"] == "new"
    runner.run("a", "newer", rec.work("a"), rec.clear("a"), legacy_digest="other")
    assert rec.calls == ["work a", "clear a", "work a"]  # a real change still reruns


def test_the_plan_does_not_depend_on_how_the_run_folder_is_spelled(tmp_path, monkeypatch):
    """The same run under a relative or an absolute --out (or moved) reuses its stages:
    before 2026-12-24 the training and evaluation hashes held the folder's path, and a
    rerun spelled otherwise cleared every checkpoint."""
    monkeypatch.chdir(tmp_path)
    cfg = PRESETS["science-geometry"]
    spellings = ["runs/x", str(tmp_path / "runs" / "x")]
    digests = [
        {s.name: s.digest for s in plan(dataclasses.replace(cfg, out=out), Layout(Path(out)))}
        for out in spellings
    ]
    assert digests[0] == digests[1]
    moved = plan(dataclasses.replace(cfg, out="elsewhere/y"), Layout(Path("elsewhere/y")))
    assert {s.name: s.digest for s in moved} == digests[0]
    legacy = {s.name: s.legacy_digest for s in plan(cfg, Layout(Path(cfg.out)))}
    assert legacy["train_mv_s0"] and legacy["train_mv_s0"] != digests[0]["train_mv_s0"]


def test_interrupted_stage_resumes_without_clearing(tmp_path):
    rec = Recorder()
    runner = StageRunner(tmp_path, log=lambda _: None)
    with pytest.raises(KeyboardInterrupt):
        runner.run("a", "h1", rec.work("a", fail=True), rec.clear("a"))
    assert json.loads((tmp_path / "stages" / "a.json").read_text())["status"] == "running"
    runner.run("a", "h1", rec.work("a"), rec.clear("a"))
    assert rec.calls == ["work a", "work a"]  # the layers below resume; nothing cleared


def test_uncached_stage_always_runs(tmp_path):
    rec = Recorder()
    runner = StageRunner(tmp_path, log=lambda _: None)
    runner.run("r", "h", rec.work("r"), cache=False)
    runner.run("r", "h", rec.work("r"), cache=False)
    assert rec.calls == ["work r", "work r"]


def _digests(cfg: PipelineConfig, tmp_path) -> dict[str, str]:
    return {s.name: s.digest for s in plan(cfg, Layout(tmp_path))}


def test_a_changed_setting_reruns_its_stage_and_those_after_it(tmp_path):
    base = PRESETS["tiny"]
    before = _digests(base, tmp_path)
    tok = dataclasses.replace(base, tokenizer=dataclasses.replace(base.tokenizer, vocab_size=99))
    after = _digests(tok, tmp_path)
    changed = {k for k in before if before[k] != after[k]}
    assert {"collect", "render"}.isdisjoint(changed)
    assert {"tokenizer", "train_mv", "train_icwm", "eval_exp", "ablation_no_context"} <= changed
    # Only the eval side: training is reused.
    harness = dataclasses.replace(base.eval.harness, episodes=3)
    ev = dataclasses.replace(base, eval=dataclasses.replace(base.eval, harness=harness))
    changed = {k for k, v in _digests(ev, tmp_path).items() if before[k] != v}
    assert changed == {k for k in before if k.startswith(("eval_", "ablation_"))}
    # Speed-only settings do not invalidate anything.
    harness = dataclasses.replace(base.eval.harness, workers=7)
    fast = dataclasses.replace(base, eval=dataclasses.replace(base.eval, harness=harness))
    assert _digests(fast, tmp_path) == before


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_valid_stage_configs(name, tmp_path):
    cfg = PRESETS[name]
    stages = plan(cfg, Layout(tmp_path))  # builds every Collect/Render/Fit/Train/EvalConfig
    names = [s.name for s in stages]
    settings = cfg.camera_settings
    renders = ["render"] if len(settings) == 1 else [f"render_{k}" for k in range(len(settings))]
    assert names[: 1 + len(renders)] == ["collect", *renders]
    # they train the ray oracle (science-geometry leaves it out to finish in an hour)
    with_ray = name in ("tiny", "cpu", "science", "science-camera")
    variants = ("mv", "exp", "exp_ray", "icwm") if with_ray else ("mv", "exp", "icwm")
    from icwm.pipeline.layout import runs

    assert [v for v, _, _ in runs(cfg)] == [v for v in variants for _ in cfg.train.seeds]
    assert [f"train_{run}" for _, _, run in runs(cfg)] == [n for n in names if "train" in n]
    assert len(set(s.digest for s in stages)) == len(stages)
    assert not cfg.train.model.use_proprio
    # RGB except the keypoints check of the model issue; the data follow the model's mode.
    assert cfg.train.model.obs_mode == ("keypoints" if name == "keypoints" else "rgb")
    from icwm.pipeline.jobs import render_config, train_config

    modes = render_config(cfg, Layout(tmp_path)).modes
    assert modes == ("both" if cfg.train.encoder_pretrain_steps else cfg.train.model.obs_mode)
    assert train_config(cfg, Layout(tmp_path), "icwm").data.obs_mode == cfg.train.model.obs_mode


def test_presets_are_registered_and_quickstart_defaults_to_cpu():
    for command in ("quickstart", "run"):
        _, config_type, presets = cli.load_command(command)
        assert {"tiny", "cpu", "cpu-large", "gpu", "keypoints", "qwen-tiny"} <= set(presets)
        assert {"libero-tiny", "libero-cpu", "libero-paper"} <= set(presets)
    from icwm import quickstart

    assert quickstart.DEFAULT_PRESET == "cpu"  # what `icwm quickstart` runs without --preset
    assert PRESETS["cpu"].train.variants == ("mv", "exp", "exp_ray", "icwm")
    assert config_type().train.variants == ("mv", "exp", "icwm")  # the bare config's default
    cfg = tyro.cli(config_type, args=["--eval.episodes", "3"], default=PRESETS["tiny"])
    assert cfg.eval.harness.episodes == 3 and cfg.data == PRESETS["tiny"].data
    gpu = PRESETS["gpu"]
    assert gpu.data.tasks == "all" and gpu.eval.harness.episodes * 11 >= 500  # per viewpoint


def test_random_crop_reaches_training_and_its_hash(tmp_path):
    from icwm.pipeline.jobs import train_config

    cfg = PRESETS["tiny"]
    crop = dataclasses.replace(cfg, train=cfg.train.replace(random_crop=3))
    assert train_config(crop, Layout(tmp_path), "exp_ray").random_crop == 3
    digests = [{s.name: s.digest for s in plan(c, Layout(tmp_path))} for c in (cfg, crop)]
    assert digests[0]["train_mv"] != digests[1]["train_mv"]
    assert digests[0]["tokenizer"] == digests[1]["tokenizer"]


def test_added_seeds_reuse_the_shared_stages(tmp_path):
    """The encoder (and tiny Qwen) take ``shared_seed``, not the first training seed: a
    folder trained with seeds 0-2 gets seeds 3-4 added without redoing them."""
    cfg = PRESETS["tiny"]
    more = dataclasses.replace(cfg, train=cfg.train.replace(seeds=(3, 4)))
    before, after = _digests(cfg, tmp_path), _digests(more, tmp_path)
    assert before["encoder"] == after["encoder"]
    assert encoder_config(more, Layout(tmp_path)).seed == 0
    other = dataclasses.replace(cfg, train=cfg.train.replace(shared_seed=7))
    assert _digests(other, tmp_path)["encoder"] != before["encoder"]


def test_invalid_settings_name_the_valid_choices():
    with pytest.raises(ValueError, match="choose from"):
        PipelineConfig(train=dataclasses.replace(PipelineConfig().train, variants=("bc",)))
    with pytest.raises(ValueError, match="valid: no_actions"):
        PipelineConfig(eval=dataclasses.replace(PipelineConfig().eval, ablations=("nope",)))


def test_cpu_tokenizer_ignores_the_rotation_noise_of_reach_demos(tmp_path):
    """Reach demos: a near-constant xyz move, +-0.002 rotation noise, gripper fixed. The
    cpu preset's tokenizer must not spend tokens on that noise (FAST's quantile
    normalisation stretched it to [-1, 1]: ~7 tokens per chunk, the first run's EXP 0%)."""
    import numpy as np

    from icwm.tokenizers import load_tokenizer
    from icwm.tokenizers.chunks import sliding_chunks
    from icwm.tokenizers.commands import FitConfig, fit, measure

    rng = np.random.default_rng(0)
    seqs = []
    for _ in range(200):
        move = rng.uniform(-0.6, 0.6, 3)
        a = np.zeros((int(rng.integers(5, 9)), 7))
        a[:, :3] = move + rng.normal(0, 0.003, (len(a), 3))
        a[:, 3:5] = rng.normal(0, 0.002, (len(a), 2))
        a[:, 6] = -1.0
        seqs.append(a)
    np.savez(tmp_path / "a.npz", **{f"s{i}": s for i, s in enumerate(seqs)})
    t = PRESETS["cpu"].tokenizer
    fit(FitConfig(out=tmp_path / "tok", actions=tmp_path / "a.npz", kind=t.kind,
                  vocab_size=t.vocab_size, scale=t.scale, normalize=t.normalize))  # fmt: skip
    stats = measure(load_tokenizer(tmp_path / "tok"), sliding_chunks(seqs, 5))
    assert stats["tokens mean"] <= 3 and stats["abs err max"] < 0.15
    assert stats["clipped values %"] == 0 and stats["decode failures"] == 0


def test_encoder_pretraining_is_a_stage_the_trainings_depend_on(tmp_path):
    from icwm.pipeline.jobs import render_config, train_config

    on = PRESETS["tiny"]  # pretrains its encoder (5 steps)
    trained = dataclasses.replace(on.train.model, freeze_image_encoder=False)
    base = dataclasses.replace(on, train=on.train.replace(model=trained, encoder_pretrain_steps=0))
    with pytest.raises(ValueError, match="freeze_image_encoder needs"):
        dataclasses.replace(on, train=dataclasses.replace(on.train, encoder_pretrain_steps=0))
    names = [s.name for s in plan(on, Layout(tmp_path))]
    assert names.index("render") < names.index("encoder") < names.index("train_mv")
    assert "encoder" not in [s.name for s in plan(base, Layout(tmp_path))]
    assert render_config(on, Layout(tmp_path)).modes == "both"
    assert train_config(on, Layout(tmp_path), "exp").encoder_init == str(tmp_path / "encoder")
    assert train_config(base, Layout(tmp_path), "exp").encoder_init == ""
    longer = dataclasses.replace(on, train=dataclasses.replace(on.train, encoder_pretrain_steps=9))
    d1, d2 = _digests(on, tmp_path), _digests(longer, tmp_path)
    assert d1["collect"] == d2["collect"] and d1["encoder"] != d2["encoder"]
    assert d1["train_mv"] != d2["train_mv"]


def test_quickstart_without_a_preset_runs_the_cpu_preset(tmp_path, capsys):
    cli.main(["quickstart", "--dry-run", "--out", str(tmp_path / "qs")])
    out = capsys.readouterr().out
    assert "(cpu)" in out.splitlines()[0]
    assert all(f"train_{v}" in out for v in ("mv", "exp", "exp_ray", "icwm"))


def test_the_report_states_the_training_threads():
    """The weights depend on the torch thread count (float sums in another order), so the
    report says which one trained (issue 17: seeds, threads, what differs across machines)."""
    from icwm.pipeline.summary import preset_lines

    one = dataclasses.replace(PRESETS["tiny"], train=PRESETS["tiny"].train.replace(threads=1))
    assert any("1 torch thread(s) while training" in line for line in preset_lines(one, None))
    default = "\n".join(preset_lines(PRESETS["tiny"], None))
    assert "torch's default threads while training" in default


def test_a_camera_yaw_model_gets_a_tokenizer_fit_in_its_cameras_frames(tmp_path):
    """action_frame camera_yaw: the tokenizer stage is fit on the chunks turned by every
    training camera's azimuth (offsets included), so its hash moves with the frame; the
    world frame leaves the tokenizer as it was."""
    from icwm.pipeline.jobs import tokenizer_config

    cfg = PRESETS["science-camera"]
    yaw = dataclasses.replace(
        cfg, train=cfg.train.replace(model=cfg.train.model.with_small(action_frame="camera_yaw"))
    )
    assert tokenizer_config(cfg, Layout(tmp_path)).yaw_azimuths == ()
    azimuths = tokenizer_config(yaw, Layout(tmp_path)).yaw_azimuths
    assert azimuths == yaw.trained_azimuths and len(azimuths) == 40  # 8 views x 5 offsets
    assert 127.0 in azimuths and 233.0 in azimuths and 135.0 not in azimuths
    before, after = _digests(cfg, tmp_path), _digests(yaw, tmp_path)
    assert before["tokenizer"] != after["tokenizer"]
    assert before["encoder"] == after["encoder"]


def test_more_heldout_scenes_are_stages_of_their_own(tmp_path):
    """eval.heldout_episodes adds, per evaluated model, one stage on the held-out azimuths
    for the scenes after the main evaluation's; every other stage keeps its hash."""
    from icwm.pipeline.jobs import eval_config

    more = PRESETS["science-geometry"]  # the preset evaluates 50 scenes per held-out view
    assert more.eval.heldout_episodes == 50
    base = dataclasses.replace(more, eval=dataclasses.replace(more.eval, heldout_episodes=0))
    before, after = _digests(base, tmp_path), _digests(more, tmp_path)
    added = sorted(set(after) - set(before))
    assert all(after[k] == before[k] for k in before)
    runs = [f"{v}_s{s}" for v in ("mv", "exp", "icwm") for s in (0, 1, 2)]
    geo = [f"icwm_s{s}_clips_geometry" for s in (0, 1, 2)]
    assert added == sorted(f"more_{r}" for r in runs + geo)
    stages = {s.name: s for s in plan(more, Layout(tmp_path))}
    assert "tcp_detector" in stages["more_icwm_s1_clips_geometry"].needs
    e = eval_config(more, Layout(tmp_path), "icwm", run="icwm_s1", geometry=True, more=True)
    assert (e.azimuths, e.first_episode, e.episodes) == ("heldout", 10, 40)
    assert (e.label, e.ray_source) == ("icwm_geo", "clips_geometry")
    assert e.out == str(tmp_path / "results" / "more" / "icwm_s1_clips_geometry.jsonl")
    with pytest.raises(ValueError, match=r"heldout_episodes 10: more than harness.episodes"):
        dataclasses.replace(base.eval, heldout_episodes=10)
