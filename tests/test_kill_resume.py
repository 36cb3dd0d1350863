"""SIGKILL a real ``icwm`` process mid-job, rerun the same command: the result equals an
uninterrupted run's (collect, probe, eval; render is in tests/data/test_commands.py and
train in tests/train/test_resume.py). Tiny inputs: 13-62 s each measured at load 12-13
on the 2 shared cores, mostly a fresh interpreter's imports; the model-policy eval is slow."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import pytest

from icwm.data.commands import CollectConfig, ValidateConfig, collect, validate
from icwm.data.rendering import ProbeConfig, probe
from icwm.data.store import EpisodeStore
from icwm.envs.psi import camera_rig

TASK = "reach_red_block"


def kill_when(cmd: list[str], ready: Callable[[], bool], timeout_s: float = 120) -> None:
    """Run ``icwm <cmd>`` and SIGKILL it as soon as ``ready()``; fail if it ends first."""
    proc = subprocess.Popen([sys.executable, "-m", "icwm", *cmd],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline and not ready():
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the job ended before it could be killed"


def test_collect_killed_and_rerun_equals_an_uninterrupted_run(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    flags = dict(tasks=TASK, episodes=8, start_spread_m=0.08)
    collect(CollectConfig(out=str(a), **flags))
    cmd = ["data", "collect", "--out", str(b), "--tasks", TASK, "--episodes", "8",
           "--start-spread-m", "0.08"]  # fmt: skip
    done = lambda: (b / "episodes").is_dir() and len(os.listdir(b / "episodes")) >= 2  # noqa: E731
    kill_when(cmd, done)
    n_killed = len(EpisodeStore(b).episode_ids())
    assert n_killed < len(EpisodeStore(a).episode_ids()), "killed after the last episode"
    collect(CollectConfig(out=str(b), **flags))
    sa, sb = EpisodeStore(a), EpisodeStore(b)
    assert sa.episode_ids() == sb.episode_ids() and sa.rejected_ids() == sb.rejected_ids()
    for e in sa.episode_ids():
        ea, eb = sa.read_episode(e), sb.read_episode(e)
        for field in ("states", "actions", "proprio", "kept_index"):
            np.testing.assert_array_equal(getattr(ea, field), getattr(eb, field), err_msg=e)
        assert sa.meta(e) == sb.meta(e)
    assert not list(b.rglob(".tmp-*"))


def test_probe_killed_and_rerun_equals_an_uninterrupted_run(tmp_path):
    a = tmp_path / "a"
    collect(CollectConfig(out=str(a), tasks=TASK, episodes=1))
    b = tmp_path / "b"
    shutil.copytree(a, b)
    azimuths = "30,60,240,300"
    cfg = dict(azimuths=azimuths, n_probes=12, probes_per_scene=3, modes="keypoints", workers=1)
    assert probe(ProbeConfig(path=str(a), **cfg)) == 4
    cmd = ["data", "probe", "--path", str(b), "--azimuths", azimuths, "--n-probes", "12",
           "--probes-per-scene", "3", "--modes", "keypoints", "--workers", "1"]  # fmt: skip
    pools = b / "probes" / "random"
    kill_when(cmd, lambda: pools.is_dir() and any(pools.iterdir()))  # first pool being written
    assert len(EpisodeStore(b).probe_keys("random")) < 4, "killed after the last pool"
    assert probe(ProbeConfig(path=str(b), **cfg)) >= 1
    sa, sb = EpisodeStore(a), EpisodeStore(b)
    for psi in camera_rig(azimuths):
        pa, pb = (s.read_probes("random", psi.key, "keypoints") for s in (sa, sb))
        for field in ("start_obs", "actions", "end_obs"):
            np.testing.assert_array_equal(getattr(pa, field), getattr(pb, field), err_msg=psi.key)
    assert not list(b.rglob(".tmp-*"))
    validate(ValidateConfig(path=str(b)))


def test_expert_eval_killed_and_rerun_equals_an_uninterrupted_run(tmp_path):
    from icwm.eval.config import EvalConfig
    from icwm.eval.harness import run_evaluation
    from icwm.eval.results import ResultStore

    flags = dict(policy="expert", suite=TASK, azimuths="30,45,60,135", episodes=10, workers=1)
    straight = ResultStore(run_evaluation(EvalConfig(**flags, out=str(tmp_path / "a.jsonl")),
                                          show_progress=False)).records()  # fmt: skip
    out = tmp_path / "b.jsonl"
    cmd = ["eval", "--policy", "expert", "--suite", TASK, "--azimuths", "30,45,60,135",
           "--episodes", "10", "--workers", "1", "--out", str(out)]  # fmt: skip
    kill_when(cmd, lambda: out.exists() and out.read_bytes().count(b"\n") >= 2)
    assert len(ResultStore(out).records()) < 40, "killed after the last episode"
    resumed = ResultStore(run_evaluation(EvalConfig(**flags, out=str(out)),
                                         show_progress=False)).records()  # fmt: skip
    assert len(resumed) == len(straight) == 40
    assert _outcome(resumed) == _outcome(straight)


def _outcome(records):
    return {r.key: (r.success, r.steps, r.decode_failures, r.error) for r in records}


@pytest.mark.slow  # 38-62 s on the shared cores (load 11-12): two torch processes
def test_eval_killed_and_rerun_equals_an_uninterrupted_run(tmp_path):
    """A model policy (probing, sampled context): the resumed file holds every episode
    once, with the results of the uninterrupted run."""
    import torch

    from icwm.eval.config import EvalConfig
    from icwm.eval.harness import run_evaluation
    from icwm.eval.results import ResultStore
    from support.policy_toys import write_checkpoint

    torch.set_num_threads(1)
    run_dir = write_checkpoint(tmp_path / "run")
    flags = dict(checkpoint=str(run_dir), suite=TASK, azimuths="45,135", episodes=3, workers=1,
                 max_steps=6, n_probes=4)  # fmt: skip
    straight = ResultStore(run_evaluation(EvalConfig(**flags, out=str(tmp_path / "a.jsonl")),
                                          show_progress=False)).records()  # fmt: skip
    out = tmp_path / "b.jsonl"
    cmd = ["eval", "--checkpoint", str(run_dir), "--suite", TASK, "--azimuths", "45,135",
           "--episodes", "3", "--workers", "1", "--max-steps", "6", "--n-probes", "4",
           "--out", str(out)]  # fmt: skip
    kill_when(cmd, lambda: out.exists() and out.read_bytes().count(b"\n") >= 2)
    assert len(ResultStore(out).records()) < 6, "killed after the last episode"
    resumed = ResultStore(run_evaluation(EvalConfig(**flags, out=str(out)),
                                         show_progress=False)).records()  # fmt: skip
    assert len(resumed) == len(straight) == 6
    assert _outcome(resumed) == _outcome(straight)
    assert any(r.steps > 0 for r in straight)


def test_eval_resume_with_another_seed_is_refused(tmp_path):
    from icwm.errors import UserError
    from icwm.eval.config import EvalConfig
    from icwm.eval.harness import run_evaluation

    cfg = EvalConfig(policy="expert", suite=TASK, azimuths="30", episodes=1, workers=1,
                     out=str(tmp_path / "r.jsonl"))  # fmt: skip
    run_evaluation(cfg, show_progress=False)
    with pytest.raises(UserError, match=r"seed: 7 -> 8.*another --out or --label"):
        run_evaluation(EvalConfig(**{**cfg.__dict__, "seed": 8}), show_progress=False)
