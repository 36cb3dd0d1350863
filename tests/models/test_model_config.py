"""ModelConfig's shape: shared fields, one sub-config per backbone, one release of the flat
names (constructor, attribute reads, saved config.json, CLI flags)."""

import dataclasses
import json
import warnings
from pathlib import Path

import pytest
import tyro

from icwm.models.config import (
    ModelConfig,
    QwenConfig,
    SmallBackboneConfig,
    rewrite_legacy_flags,
)
from icwm.train.commands import PRESETS
from icwm.train.config import TrainConfig, config_from_dict, config_to_dict

OLD_CONFIG = Path(__file__).parents[1] / "train" / "data" / "flat_model_config_v0.json"


def test_backbone_settings_live_in_their_own_sub_config():
    shared = {f.name for f in dataclasses.fields(ModelConfig)}
    small = {f.name for f in dataclasses.fields(SmallBackboneConfig)}
    assert {"small", "qwen", "variant", "obs_mode", "n_context", "chunk"} <= shared
    assert {"d_model", "n_layer", "conv_channels", "spatial_keypoints", "keypoint_hidden"} <= small
    assert not shared & small  # nothing declared twice
    assert "qwen_path" not in shared  # the Qwen checkpoint is QwenConfig.path
    with pytest.raises(ValueError, match=r"SmallBackboneConfig\.d_model must be >= 1"):
        SmallBackboneConfig(d_model=0)
    with pytest.raises(ValueError, match="too small for 3 conv layers"):
        ModelConfig(obs_mode="rgb", image_size=4)


def test_flat_names_still_construct_replace_and_read_with_a_deprecation_warning():
    nested = ModelConfig(
        small=SmallBackboneConfig(d_model=64, n_head=2), qwen=QwenConfig(path="/q")
    )
    with pytest.warns(DeprecationWarning, match=r"small\.d_model"):
        flat = ModelConfig(d_model=64, n_head=2, qwen_path="/q")
    assert flat == nested
    with pytest.warns(DeprecationWarning, match=r"small\.n_layer"):
        replaced = dataclasses.replace(nested, n_layer=2)
    assert replaced.small == dataclasses.replace(nested.small, n_layer=2)
    with pytest.warns(DeprecationWarning, match=r"read ModelConfig\.small\.d_model"):
        assert nested.d_model == 64
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new names warn about nothing
        assert nested.with_small(n_layer=2) == replaced
        assert nested.with_qwen(lora_rank=8).qwen.lora_rank == 8


def test_a_checkpoint_config_json_written_before_the_sub_configs_loads():
    old = json.loads(OLD_CONFIG.read_text())
    assert "d_model" in old["model"] and "small" not in old["model"]  # really the old shape
    cfg = config_from_dict(TrainConfig, old)
    assert cfg.model.small.d_model == old["model"]["d_model"] == 32
    assert cfg.model.small.conv_channels == tuple(old["model"]["conv_channels"])
    assert cfg.model.small.freeze_image_encoder is True
    assert cfg.model.small.instruction_vocab == tuple(old["model"]["instruction_vocab"])
    assert cfg.model.qwen == QwenConfig()
    # saved again it has today's shape, and that loads to the same config
    again = json.loads(json.dumps(config_to_dict(cfg)))
    assert "d_model" not in again["model"] and again["model"]["small"]["d_model"] == 32
    assert config_from_dict(TrainConfig, again) == cfg
    with pytest.raises(ValueError, match="unknown fields"):
        config_from_dict(TrainConfig, {**again, "model": {**again["model"], "d_modl": 3}})


def test_old_qwen_path_in_a_saved_config_becomes_qwen_path():
    old = dataclasses.asdict(ModelConfig(backbone="qwen", obs_mode="rgb", image_size=224))
    flat = {k: v for k, v in old.items() if k not in ("small",)}
    flat.update(dataclasses.asdict(SmallBackboneConfig(clip_layout="separate")))
    flat["qwen_path"] = "/models/qwen"
    cfg = config_from_dict(ModelConfig, flat)
    assert cfg.qwen.path == "/models/qwen" and cfg.small.clip_layout == "separate"


def _parse(args):
    return tyro.cli(TrainConfig, args=args, default=PRESETS["paper"])


def test_qwen_settings_from_the_train_command_line_are_saved_and_restored():
    cfg = _parse(
        ["--model.qwen.lora-rank", "16", "--model.qwen.path", "/m", "--model.qwen.freeze-vision"]
    )
    assert cfg.model.qwen.lora_rank == 16 and cfg.model.qwen.freeze_vision
    back = config_from_dict(TrainConfig, json.loads(json.dumps(config_to_dict(cfg))))
    assert back.model.qwen == cfg.model.qwen and back == cfg


def test_old_flat_flags_are_renamed_with_a_message(capsys):
    old = ["--model.d-model", "32", "--model.no-freeze-image-encoder", "--model.qwen-path=/m"]
    new = rewrite_legacy_flags(old + ["--steps", "3"])
    assert new == [
        "--model.small.d-model",
        "32",
        "--model.small.no-freeze-image-encoder",
        "--model.qwen.path=/m",
        "--steps",
        "3",
    ]
    err = capsys.readouterr().err
    assert "--model.d-model is deprecated" in err and "--model.small.d-model" in err
    assert rewrite_legacy_flags(["--train.model.n-layer", "2"]) == [
        "--train.model.small.n-layer",
        "2",
    ]
    cfg = _parse(new)
    assert cfg.model.small.d_model == 32 and cfg.model.qwen.path == "/m"
    assert _parse(["--model.small.d-model", "32", "--model.qwen.path", "/m"]).model == cfg.model
