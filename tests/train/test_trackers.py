"""Training logs go through accelerate's trackers: TensorBoard by default (tested in
test_resume: the same train/* tags in <out>/tb), none, or wandb when installed."""

import importlib.util

import pytest

from icwm.train.loop import log_trackers
from support.train_toys import fit_toy, toy_config


def test_log_with_none_writes_no_events(tmp_path):
    fit_toy(toy_config(tmp_path, steps=4, log_with="none"))
    run = tmp_path / "run"
    assert (run / "checkpoints" / "latest").exists() and not (run / "tb").exists()


def test_tracker_names():
    assert log_trackers("tensorboard") == ["tensorboard"]
    assert log_trackers("none") == []
    if importlib.util.find_spec("wandb") is None:
        with pytest.raises(ImportError, match="pip install wandb"):
            log_trackers("tensorboard+wandb")
    else:
        assert log_trackers("tensorboard+wandb") == ["tensorboard", "wandb"]
