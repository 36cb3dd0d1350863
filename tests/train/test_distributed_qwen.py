"""The Qwen backbone (tiny, tied embeddings) through two CPU processes (torchrun, gloo,
DDP): weights gathered with ``accelerator.get_state_dict``, exact resume; and the Qwen
settings from the ``icwm train`` command line into config.json and back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers", minversion="5.0")

from icwm.train.checkpoint import resolve_checkpoint  # noqa: E402

SCRIPT = """
import sys
from pathlib import Path
import numpy as np
import torch
from icwm.data.dataset import DatasetConfig, collate
from icwm.models import build_model
from icwm.models.config import ModelConfig
from icwm.models.qwen import QwenConfig
from icwm.tokenizers import load_tokenizer
from icwm.train.config import TrainConfig
from icwm.train.loop import fit

class Samples:
    def __len__(self):
        return 8
    def __getitem__(self, i):
        rng = np.random.default_rng(i)
        img = lambda *s: torch.from_numpy(rng.integers(0, 256, (*s, 3, 56, 56), dtype=np.uint8))
        return {"query_obs": img(), "context_start": img(2), "context_end": img(2),
                "context_actions": torch.from_numpy(rng.uniform(-1, 1, (2, 5, 7))).float(),
                "context_mask": torch.ones(2, dtype=torch.bool), "instruction": "reach",
                "camera": torch.tensor([30.0, 35.0]), "proprio": torch.zeros(8),
                "actions": torch.from_numpy(rng.uniform(-1, 1, (5, 7))).float(),
                "psi_key": "az030"}

root, out, stop = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]) or None
tok = load_tokenizer(str(root / "tok"))
model_cfg = ModelConfig(variant="icwm", backbone="qwen", obs_mode="rgb", image_size=56,
                        n_context=2,
                        qwen=QwenConfig(dtype="float32", path=str(root / "tiny-qwen")))
cfg = TrainConfig(model=model_cfg, data=DatasetConfig(path="unused", obs_mode="rgb"),
                  tokenizer=str(root / "tok"), out=out, steps=4, batch_size=4, lr=1e-3,
                  warmup_steps=1, log_every=1, ckpt_every=2, resume=True)
torch.manual_seed(0)
fit(cfg, build_model(model_cfg, tok), Samples(), collate, tok, stop_after=stop)
"""


def _torchrun(root: Path, name: str, stop_after: int) -> None:
    script = root / "ddp_qwen_fit.py"
    script.write_text(SCRIPT)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone"]
    cmd += [str(script), str(root), str(root / name), str(stop_after)]
    subprocess.run(cmd, check=True, timeout=1800)  # startup alone took 6 min at load 13


@pytest.mark.timeout(3000)
@pytest.mark.slow  # three torchrun launches of two processes: 5-20 min on the busy 2 cores
def test_two_process_qwen_run_gathers_and_resumes_exactly(tmp_path):
    import safetensors.torch

    from icwm.models.qwen.tiny import write_tiny_checkpoint
    from icwm.tokenizers.binning import BinningTokenizer
    from icwm.train.checkpoint import load_model

    write_tiny_checkpoint(tmp_path / "tiny-qwen")
    BinningTokenizer(time_horizon=5, action_dim=7, normalizer=None, n_bins=16).save(
        tmp_path / "tok"
    )
    _torchrun(tmp_path, "a", 0)
    _torchrun(tmp_path, "b", 3)  # killed after step 3: the latest checkpoint is step 2
    assert resolve_checkpoint(tmp_path / "b").name == "step_00000002"
    _torchrun(tmp_path, "b", 0)
    straight = safetensors.torch.load_file(
        str(resolve_checkpoint(tmp_path / "a") / "model.safetensors")
    )
    resumed = safetensors.torch.load_file(
        str(resolve_checkpoint(tmp_path / "b") / "model.safetensors")
    )
    assert straight.keys() == resumed.keys()
    for k in straight:
        torch.testing.assert_close(resumed[k], straight[k], rtol=1e-6, atol=1e-7, msg=k)
    model, _, cfg = load_model(tmp_path / "a")  # tied rows stored once, loaded strictly
    assert cfg.model.qwen.dtype == "float32" and type(model).__name__ == "QwenActionModel"


def test_qwen_settings_from_the_command_line_are_saved_and_restored(tmp_path):
    import json

    import tyro

    from icwm.train.commands import PRESETS
    from icwm.train.config import TrainConfig, config_from_dict, config_to_dict

    args = ["--model.qwen.lora-rank", "16", "--model.qwen.dtype", "float32"]
    args += ["--model.qwen.freeze-vision", "--model.qwen.gradient-checkpointing"]
    cfg = tyro.cli(TrainConfig, args=args, default=PRESETS["paper"])
    q = cfg.model.qwen
    assert (q.lora_rank, q.dtype, q.freeze_vision, q.gradient_checkpointing) == (
        16, "float32", True, True,
    )  # fmt: skip
    text = json.dumps(config_to_dict(cfg))
    assert config_from_dict(TrainConfig, json.loads(text)) == cfg
    with pytest.raises(SystemExit):
        tyro.cli(TrainConfig, args=["--model.qwen.dtype", "int8"], default=PRESETS["paper"])
