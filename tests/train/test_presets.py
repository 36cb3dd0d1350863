import pytest
import tyro

from icwm import cli
from icwm.train.commands import PRESETS


def test_presets_are_registered_and_overridable():
    fn, config_type, presets = cli.load_command("train")
    assert fn.__name__ == "train" and set(presets) == {"paper", "cpu-small", "cpu-medium"}
    cfg = tyro.cli(
        config_type,
        args=["--model.variant", "mv", "--steps", "7", "--out", "runs/x"],
        default=PRESETS["cpu-small"],
    )
    assert cfg.model.variant == "mv" and cfg.steps == 7 and cfg.out == "runs/x"
    assert cfg.lr == PRESETS["cpu-small"].lr
    # The data side follows the model: mv reads no clips.
    assert cfg.aligned().data.n_context == 0
    assert PRESETS["cpu-small"].aligned().data.n_context == 5


def test_paper_preset_matches_the_paper():
    p = PRESETS["paper"]
    assert (p.lr, p.warmup_steps, p.weight_decay) == (5e-5, 50_000, 1e-4)
    assert p.model.backbone == "qwen" and p.model.chunk == 5 and p.model.n_context == 5


def test_unknown_preset_names_valid_ones():
    with pytest.raises(SystemExit, match="cpu-medium, cpu-small, paper"):
        cli.main(["train", "--preset", "huge"])


def test_a_frozen_image_encoder_needs_a_pretrained_one():
    import dataclasses

    base = PRESETS["cpu-small"]
    frozen = dataclasses.replace(base.model, obs_mode="rgb").with_small(freeze_image_encoder=True)
    with pytest.raises(ValueError, match="--encoder-init"):
        dataclasses.replace(base, model=frozen, encoder_init="")
    assert dataclasses.replace(base, model=frozen, encoder_init="runs/enc").encoder_init
