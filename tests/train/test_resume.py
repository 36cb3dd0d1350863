import dataclasses
import json

import pytest
import torch

from icwm.train.checkpoint import CheckpointError, latest_checkpoint
from support import child_env
from support.train_toys import fit_toy, toy_config


def _weights(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("num_workers", [0, 2])
def test_interrupted_and_resumed_run_matches_uninterrupted(tmp_path, num_workers):
    # With workers, the dataset's randomness runs in other processes; only the per-item
    # seeds keep it in step across a resume.
    straight = _weights(fit_toy(toy_config(tmp_path / "a", num_workers=num_workers)))

    cfg = toy_config(tmp_path / "b", resume=True, num_workers=num_workers)
    first = _weights(fit_toy(cfg, stop_after=6))  # killed at step 6: last checkpoint is 4
    assert latest_checkpoint(tmp_path / "b" / "run" / "checkpoints").name == "step_00000004"
    resumed = _weights(fit_toy(cfg))  # fresh model object, state from checkpoint 4

    assert any(not torch.equal(first[k], straight[k]) for k in straight)
    for k in straight:
        torch.testing.assert_close(resumed[k], straight[k], rtol=1e-6, atol=1e-7, msg=k)


def test_different_seed_gives_different_weights(tmp_path):
    # Guards the test above: equality must come from the resume, not from training being
    # insensitive to the data stream.
    a = _weights(fit_toy(toy_config(tmp_path / "a")))
    b = _weights(fit_toy(toy_config(tmp_path / "b", seed=1)))
    assert any(not torch.allclose(a[k], b[k]) for k in a)


def test_existing_run_without_resume_is_refused(tmp_path):
    cfg = toy_config(tmp_path, steps=4)
    fit_toy(cfg)
    with pytest.raises(FileExistsError, match="--resume"):
        fit_toy(cfg)


def test_resume_with_other_model_config_is_refused(tmp_path):
    cfg = toy_config(tmp_path, steps=4, resume=True)
    fit_toy(cfg)
    other = dataclasses.replace(cfg, model=cfg.model.with_small(d_model=64))
    with pytest.raises(CheckpointError, match=r"model\.small\.d_model"):
        fit_toy(other)


def test_run_dir_has_config_tensorboard_and_checkpoints(tmp_path):
    cfg = toy_config(tmp_path, steps=8, keep_checkpoints=1)
    fit_toy(cfg)
    run = tmp_path / "run"
    saved = json.loads((run / "config.json").read_text())
    assert saved["steps"] == 8 and saved["model"]["variant"] == cfg.model.variant
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    for tag in ("loss", "lr", "grad_norm", "samples_per_s"):
        assert [e.step for e in events.Scalars(f"train/{tag}")] == [2, 4, 6, 8], tag
    lrs = [e.value for e in events.Scalars("train/lr")]
    assert lrs[0] > lrs[1] > lrs[2] > lrs[3]  # warmup is over by step 2, cosine decays
    ckpts = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert ckpts == ["latest", "step_00000008"]  # older ones pruned, no temp dirs left
    state = json.loads((run / "checkpoints" / "step_00000008" / "trainer_state.json").read_text())
    assert state["step"] == 8 and state["samples_seen"] == 64 and state["epoch"] == 1


@pytest.mark.slow  # ~5 s idle, 20 s on the shared cores (a fresh interpreter imports torch)
def test_killed_process_resumes_to_the_same_weights(tmp_path):
    """SIGKILL a real training process after its first checkpoint, resume here."""
    import os
    import signal
    import subprocess
    import sys
    import time

    straight = _weights(fit_toy(toy_config(tmp_path / "a", steps=16)))
    cfg = toy_config(tmp_path / "b", steps=16, resume=True)
    script = (
        "import sys\n"
        "from support.train_toys import fit_toy, toy_config\n"
        "from pathlib import Path\n"
        "fit_toy(toy_config(Path(sys.argv[1]), steps=16, resume=True), delay_s=0.02)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "b")], env=child_env())
    latest = tmp_path / "b" / "run" / "checkpoints" / "latest"
    deadline = time.monotonic() + 120
    while not latest.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = latest_checkpoint(latest.parent).name
    assert killed_at != "step_00000016"

    resumed = _weights(fit_toy(cfg))
    for k in straight:
        torch.testing.assert_close(resumed[k], straight[k], rtol=1e-6, atol=1e-7, msg=k)


def test_bf16_and_fp32_runs_share_a_process(tmp_path):
    fp32 = _weights(fit_toy(toy_config(tmp_path / "a", steps=4)))
    bf16 = _weights(fit_toy(toy_config(tmp_path / "b", steps=4, mixed_precision="bf16")))
    again = _weights(fit_toy(toy_config(tmp_path / "c", steps=4)))
    assert all(v.dtype == torch.float32 for v in bf16.values())  # fp32 master weights
    assert any(not torch.equal(fp32[k], bf16[k]) for k in fp32)  # autocast was active
    for k in fp32:
        torch.testing.assert_close(bf16[k], fp32[k], rtol=0, atol=1e-2)
        assert torch.equal(again[k], fp32[k])


def test_resume_with_a_refitted_tokenizer_is_refused(tmp_path):
    cfg = toy_config(tmp_path, steps=4, resume=True)
    fit_toy(cfg)
    (tmp_path / "tok" / "tokenizer.json").write_text('{"kind": "toy", "vocab_size": 17}')
    with pytest.raises(CheckpointError, match="tokenizer in .* differs"):
        fit_toy(cfg)
