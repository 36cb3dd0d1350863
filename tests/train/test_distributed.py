"""Two CPU processes (torchrun, gloo): the DDP path, per-rank RNG files, exact resume."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from icwm.train.checkpoint import resolve_checkpoint
from support import child_env

SCRIPT = """
import sys
from pathlib import Path
from support.train_toys import fit_toy, toy_config
stop = int(sys.argv[2]) or None
fit_toy(toy_config(Path(sys.argv[1]), steps=8, ckpt_every=3, resume=True), stop_after=stop)
"""


def _torchrun(tmp_path: Path, name: str, stop_after: int) -> None:
    script = tmp_path / "ddp_fit.py"
    script.write_text(SCRIPT)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2"]
    cmd += ["--standalone", str(script), str(tmp_path / name)]
    subprocess.run([*cmd, str(stop_after)], check=True, timeout=300, env=child_env())


def _weights(run: Path) -> dict:
    import safetensors.torch

    return safetensors.torch.load_file(str(resolve_checkpoint(run) / "model.safetensors"))


@pytest.mark.slow
def test_two_process_run_resumes_exactly(tmp_path):
    _torchrun(tmp_path, "a", 0)
    _torchrun(tmp_path, "b", 5)  # stopped after step 5; latest checkpoint is 3
    ckpt = resolve_checkpoint(tmp_path / "b" / "run")
    assert ckpt.name == "step_00000003"
    assert {p.name for p in ckpt.glob("rng_rank*.pt")} == {"rng_rank0.pt", "rng_rank1.pt"}
    _torchrun(tmp_path, "b", 0)
    straight, resumed = _weights(tmp_path / "a" / "run"), _weights(tmp_path / "b" / "run")
    for k in straight:
        torch.testing.assert_close(resumed[k], straight[k], rtol=1e-6, atol=1e-7, msg=k)
