import dataclasses
import json

import pytest
import torch

from icwm.train import checkpoint as ck
from icwm.train.config import TrainConfig, config_from_dict, config_to_dict
from support.train_toys import ToyModel, fit_toy, toy_config


@pytest.fixture
def trained(tmp_path):
    cfg = toy_config(tmp_path, steps=4, ckpt_every=4)
    model = fit_toy(cfg)
    return cfg, model, ck.resolve_checkpoint(cfg.out)


def test_config_round_trips_through_json(tmp_path):
    cfg = toy_config(tmp_path, betas=(0.8, 0.9), mixed_precision="bf16")
    back = config_from_dict(TrainConfig, json.loads(json.dumps(config_to_dict(cfg))))
    assert back == cfg and isinstance(back.model.small.conv_channels, tuple)
    with pytest.raises(ValueError, match="unknown fields"):
        config_from_dict(TrainConfig, {**config_to_dict(cfg), "stepz": 3})


def test_bad_config_values_name_the_choices(tmp_path):
    with pytest.raises(ValueError, match=r"'no', 'bf16', 'fp16'"):
        toy_config(tmp_path, mixed_precision="fp8")
    with pytest.raises(ValueError, match="batch_size"):
        toy_config(tmp_path, batch_size=0)


def test_weights_reload_exactly(trained):
    _, model, ckpt = trained
    fresh = ToyModel()
    ck.load_weights(fresh, ckpt)
    for k, v in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v)


def test_truncated_weights_are_named(trained):
    _, _, ckpt = trained
    path = ckpt / ck.MODEL_FILE
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ck.CheckpointError, match="model.safetensors has 100 bytes"):
        ck.verify_checkpoint(ckpt)
    with pytest.raises(ck.CheckpointError, match="corrupted"):
        ck.load_weights(ToyModel(), ckpt)


def test_flipped_byte_and_missing_file_are_named(trained):
    _, _, ckpt = trained
    original = (ckpt / "optimizer.pt").read_bytes()
    data = bytearray(original)
    data[-10] ^= 0xFF
    (ckpt / "optimizer.pt").write_bytes(bytes(data))
    with pytest.raises(ck.CheckpointError, match=r"optimizer.pt is corrupted \(sha256"):
        ck.verify_checkpoint(ckpt)
    (ckpt / "optimizer.pt").write_bytes(original)
    ck.verify_checkpoint(ckpt)
    (ckpt / "scheduler.pt").unlink()
    with pytest.raises(ck.CheckpointError, match="missing scheduler.pt"):
        ck.verify_checkpoint(ckpt)
    (ckpt / ck.MANIFEST_FILE).unlink()
    with pytest.raises(ck.CheckpointError, match="incomplete"):
        ck.verify_checkpoint(ckpt)


def test_weights_of_another_architecture_are_refused(trained):
    _, _, ckpt = trained
    with pytest.raises(ck.CheckpointError, match=r"inp.weight: stored \(32, 8\), model \(64, 8\)"):
        ck.load_weights(ToyModel(width=64), ckpt)
    with pytest.raises(ck.CheckpointError, match="does not fit"):
        ck.load_weights(torch.nn.Linear(2, 2), ckpt)


def test_resolve_names_what_is_wrong(tmp_path, trained):
    cfg, _, ckpt = trained
    assert ck.resolve_checkpoint(cfg.out) == ckpt and ck.resolve_checkpoint(ckpt) == ckpt
    with pytest.raises(ck.CheckpointError, match="neither a checkpoint"):
        ck.resolve_checkpoint(tmp_path / "nowhere")
    (ckpt.parent / "latest").write_text("step_99999999\n")
    with pytest.raises(ck.CheckpointError, match="step_99999999, which does not exist"):
        ck.resolve_checkpoint(cfg.out)


def test_interrupted_write_leaves_previous_checkpoint_intact(tmp_path, monkeypatch):
    cfg = toy_config(tmp_path, steps=8, ckpt_every=4, resume=True)
    fit_toy(dataclasses.replace(cfg, steps=8), stop_after=4)  # checkpoint 4 written

    def crash(*args, **kwargs):
        raise KeyboardInterrupt  # killed while writing the optimizer of checkpoint 8

    monkeypatch.setattr(ck.torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        fit_toy(cfg)
    monkeypatch.undo()
    root = tmp_path / "run" / "checkpoints"
    assert ck.latest_checkpoint(root).name == "step_00000004"
    ck.verify_checkpoint(root / "step_00000004")
    assert not (root / "step_00000008").exists()
    fit_toy(cfg)  # resumes from 4 and cleans the temp dir
    assert ck.latest_checkpoint(root).name == "step_00000008"
    assert not list(root.glob(".tmp-*"))


def test_manifest_entries_stay_inside_the_checkpoint(trained, tmp_path):
    _, _, ckpt = trained
    manifest_path = ckpt / ck.MANIFEST_FILE
    good = json.loads(manifest_path.read_text())
    outside = tmp_path / "secret.txt"
    outside.write_text("x")
    for rel in ("../../secret.txt", str(outside), "tokenizer/../../x"):
        manifest_path.write_text(json.dumps({**good, rel: {"bytes": 1, "sha256": None}}))
        with pytest.raises(ck.CheckpointError, match="is outside the checkpoint"):
            ck.verify_checkpoint(ckpt)
    (ckpt / "link").symlink_to(outside)  # a link out of the checkpoint is outside too
    manifest_path.write_text(json.dumps({**good, "link": {"bytes": 1, "sha256": None}}))
    with pytest.raises(ck.CheckpointError, match="'link' is outside"):
        ck.verify_checkpoint(ckpt)


def test_malformed_manifest_is_named(trained):
    _, _, ckpt = trained
    manifest_path = ckpt / ck.MANIFEST_FILE
    good = json.loads(manifest_path.read_text())
    no_bytes = {k: {"sha256": v["sha256"]} for k, v in good.items()}
    manifest_path.write_text(json.dumps(no_bytes))
    with pytest.raises(ck.CheckpointError, match=r"entry '.*' lacks an integer 'bytes' field"):
        ck.verify_checkpoint(ckpt)
    manifest_path.write_text("[]")
    with pytest.raises(ck.CheckpointError, match=r"manifest.json must map .* not a list"):
        ck.verify_checkpoint(ckpt)


def test_rng_state_loads_without_running_pickled_code(trained, tmp_path):
    """Every .pt of a checkpoint loads with weights_only=True (tensors, lists, numbers),
    and a pickle that would run code is refused rather than executed."""
    import pickle

    _, _, ckpt = trained
    for pt in sorted(ckpt.glob("*.pt")):
        torch.load(pt, weights_only=True)
    state = torch.load(ckpt / "rng_rank0.pt", weights_only=True)
    ck.set_rng_state(state)
    a = torch.rand(3)
    ck.set_rng_state(state)
    assert torch.equal(a, torch.rand(3))
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"python": Evil()}, ckpt / "rng_rank0.pt")
    with pytest.raises(pickle.UnpicklingError):
        torch.load(ckpt / "rng_rank0.pt", weights_only=True)
    assert not marker.exists()
