"""TrainStage nests icwm train's TrainConfig (``train.run``): every preset's runs get the
TrainConfig, and so the stage hashes, they got when TrainStage mirrored its fields."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import tyro

from icwm.data.dataset import DatasetConfig
from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.jobs import train_config
from icwm.pipeline.layout import Layout, run_name, runs
from icwm.pipeline.owned_fields import RENAMED_FLAGS
from icwm.pipeline.presets import PRESETS
from icwm.pipeline.steps import plan
from icwm.registry import rename_flags
from icwm.train.config import TrainConfig


def _flat_train_config(cfg: PipelineConfig, lay: Layout, variant: str, seed: int) -> TrainConfig:
    """The mirrored TrainStage's mapping (icwm.pipeline.steps.train_config at main 4bac347,
    reading the stage's fields by their old names): each field copied one by one."""
    t = cfg.train
    data = DatasetConfig(
        path=str(lay.dataset), views=cfg.data.render.azimuths, obs_mode=t.model.obs_mode,
        context_source=t.context_source, in_memory=True, seed=seed,
    )  # fmt: skip
    model = dataclasses.replace(t.model, variant=variant, image_size=cfg.data.render.image_size)
    if t.qwen_tiny:
        model = model.with_qwen(path=str(lay.qwen_tiny))
    return TrainConfig(
        model=model, data=data, tokenizer=str(lay.tokenizer),
        out=str(lay.run_dir(run_name(cfg, variant, seed))), steps=t.steps,
        batch_size=t.batch_size, lr=t.lr, warmup_steps=t.warmup_steps, seed=seed,
        mixed_precision=t.mixed_precision,
        context_pool_per_view=t.context_pool_per_view if variant == "icwm" else 0,
        encoder_init=str(lay.encoder) if t.encoder_pretrain_steps else "",
        num_workers=t.num_workers, ckpt_every=min(t.ckpt_every, t.steps),
        random_crop=t.random_crop, log_every=max(1, min(10, t.steps)), resume=True,
    ).aligned()  # fmt: skip


# The mirrored stage predates data.azimuth_offsets (turned rigs train on other views); the
# presets with offsets are checked against their flags in tests/pipeline/test_science_e2e.py.
UNTURNED = [n for n in sorted(PRESETS) if not PRESETS[n].data.azimuth_offsets]


@pytest.mark.parametrize("name", UNTURNED)
def test_every_run_gets_the_train_config_the_mirrored_stage_gave(name):
    cfg = PRESETS[name]
    lay = Layout(Path(cfg.out))
    for variant, seed, _ in runs(cfg):
        assert train_config(cfg, lay, variant, seed) == _flat_train_config(cfg, lay, variant, seed)


# The train stages' digests at main 4bac347 (before TrainStage nested TrainConfig), with
# the preset's own --out as the root (the dataset path was hashed then): run directories
# made before must still be recognised as done, through the stages' legacy digests since
# the hashes stopped naming the folder (2026-12-24).
MAIN_DIGESTS = {
    "cpu": {"train_mv": "3d2ca6e6908fc404", "train_exp": "6992f8e6cd4f66ae",
            "train_icwm": "545839993d5bca9e"},
    "tiny": {"train_mv": "a82049a912e5df35", "train_exp": "ae45ceb9023f0683",
             "train_exp_ray": "351430a820389a13", "train_icwm": "a3e2d17a5e914bc8"},
    "keypoints": {"train_mv": "76146cd16a24541c", "train_exp": "1ba79ab30bf1e497",
                  "train_icwm": "84a8a6ea88513db4"},
    "libero-paper": {"train_mv": "75aacef502dcbd0f", "train_exp": "b5c8653b4f0d76d8",
                     "train_icwm": "975af788a6edc852"},
    "qwen-tiny": {"train_mv": "43ea63f9273b5f6d", "train_exp": "8fcf06927d5d53a1",
                  "train_icwm": "10d9a1235aace286"},
    "science": {"train_mv_s0": "aeaff0e573aaf741", "train_exp_s1": "8d465d27706192c0",
                "train_icwm_s2": "59933a7183868f2f"},
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(MAIN_DIGESTS))
def test_train_stage_hashes_are_those_of_before_the_nesting(name):
    cfg = PRESETS[name]
    digests = {s.name: s.legacy_digest for s in plan(cfg, Layout(Path(cfg.out)))}
    assert {k: digests[k] for k in MAIN_DIGESTS[name]} == MAIN_DIGESTS[name]


def test_the_old_names_read_and_replace_the_nested_config():
    t = PRESETS["gpu"].train
    assert (t.steps, t.batch_size, t.lr) == (t.run.steps, t.run.batch_size, t.run.lr) == (
        30_000, 256, 5e-4,
    )  # fmt: skip
    assert t.model is t.run.model and t.context_source == t.run.data.context_source == "segments"
    r = t.replace(steps=7, context_source="probes", seeds=(1, 2))
    assert (r.run.steps, r.run.data.context_source, r.seeds) == (7, "probes", (1, 2))
    assert r.run.model == t.run.model and r.run.data.in_memory


def test_flags_keep_their_names_and_the_old_context_source_flag_converts(capsys):
    args = rename_flags(["--train.context-source", "segments"], RENAMED_FLAGS, "icwm run")
    assert "use --train.data.context-source" in capsys.readouterr().err
    args += ["--train.steps", "9", "--train.batch-size", "3", "--train.mixed-precision", "bf16"]
    cfg = tyro.cli(PipelineConfig, args=args, default=PRESETS["tiny"])
    assert cfg.train.context_source == "segments" and cfg.train.steps == 9
    assert (cfg.train.batch_size, cfg.train.mixed_precision) == (3, "bf16")
    assert cfg.train.model == PRESETS["tiny"].train.model


@pytest.mark.parametrize(
    ("field", "value", "source"),
    [
        ("seed", 3, "train.seeds"),
        ("out", "x", "--out"),
        ("resume", False, "resumes"),
        ("data.views", "all", "data.render.azimuths"),
        ("data.n_context", 2, "train.model.n_context"),
        ("model.variant", "mv", "train.variants"),
        ("model.image_size", 32, "data.render.image_size"),
    ],
)
def test_per_run_fields_are_refused_not_overwritten(field, value, source):
    run = PipelineConfig().train.run
    head, _, name = field.rpartition(".")
    if head:
        run = dataclasses.replace(
            run, **{head: dataclasses.replace(getattr(run, head), **{name: value})}
        )
    else:
        run = dataclasses.replace(run, **{name: value})
    with pytest.raises(ValueError, match=rf"train\.{field} is set by the pipeline .*{source}"):
        PipelineConfig(train=dataclasses.replace(PipelineConfig().train, run=run))
