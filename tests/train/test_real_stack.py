"""run_training and load_model over the real DemoDataset, tokenizer and SmallICWM."""

import dataclasses
import functools
import json

import pytest
import torch

from icwm.data.dataset import DemoDataset, collate
from icwm.train.checkpoint import load_model
from icwm.train.commands import run_training
from support.tiny_real import tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("variant", ["mv", "exp", "icwm"])
def test_run_training_then_load_model_generates(tmp_path, variant):
    run_dir = run_training(tiny_config(tmp_path, variant))
    model, tokenizer, cfg = load_model(run_dir)
    assert cfg.model.variant == variant and not model.training
    assert cfg.data.n_context == (2 if variant == "icwm" else 0)  # data follows the model
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["model"]["small"]["instruction_vocab"] == list(cfg.model.small.instruction_vocab)
    assert "red" in cfg.model.small.instruction_vocab
    batch = collate([DemoDataset(cfg.data)[i] for i in range(2)])
    ids = model.generate(batch, max_new_tokens=8)
    assert len(ids) == 2 and all(0 <= i < tokenizer.vocab_size for row in ids for i in row)


def test_real_stack_resumes_exactly(tmp_path, monkeypatch):
    from icwm.train import loop

    straight, _, _ = load_model(run_training(tiny_config(tmp_path, out=str(tmp_path / "a"))))

    cfg = tiny_config(tmp_path, out=str(tmp_path / "b"), resume=True)
    # Interrupt after 4 of 6 steps (last checkpoint: 3), as a kill would.
    with monkeypatch.context() as m:
        m.setattr(loop, "fit", functools.partial(loop.fit, stop_after=4))
        run_training(cfg)
    assert (tmp_path / "b" / "checkpoints" / "latest").read_text().strip() == "step_00000003"
    resumed, _, _ = load_model(run_training(cfg))
    for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7, msg=k)


def test_mismatched_tokenizer_horizon_is_named(tmp_path):
    cfg = tiny_config(tmp_path)
    bad = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, chunk=4))
    with pytest.raises(ValueError, match="chunks of 5 steps but model.chunk=4"):
        run_training(bad)


def test_icwm_train_command_line(tmp_path, capsys):
    from icwm import cli

    cfg = tiny_config(tmp_path)
    args = ["train", "--preset", "cpu-small", "--data.path", cfg.data.path]
    args += ["--data.views", "stored", "--tokenizer", cfg.tokenizer, "--out", cfg.out]
    args += ["--model.n-keypoints", "3", "--model.small.n-layer", "1"]
    args += ["--model.small.d-model", "32"]
    args += ["--steps", "2", "--batch-size", "4", "--warmup-steps", "1"]
    cli.main(args)
    assert "run directory" in capsys.readouterr().out
    _, _, saved = load_model(cfg.out)
    assert saved.steps == 2 and saved.lr == 1e-3  # preset + flags
    assert saved.model.small.n_layer == 1 and saved.model.small.d_model == 32
    with pytest.raises(SystemExit, match="--resume"):  # an input error: one line, status 2
        cli.main(args)
    assert "Traceback" not in capsys.readouterr().err
    cli.main([*args, "--resume"])  # already complete: resumes at step 2 and stops
