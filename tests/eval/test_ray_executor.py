"""``icwm eval --executor ray`` on a local Ray with 2 CPUs: the same records as the local
executor on the expert smoke preset, resume, and a dying worker costs one episode.

Slow: starting Ray takes 10-40 s on this machine. Run with ``pytest -m slow tests/eval``.
"""

import dataclasses
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray not installed (pip install -e '.[ray]')")

from icwm.eval.backend import PluginBackend  # noqa: E402
from icwm.eval.commands import PRESETS  # noqa: E402
from icwm.eval.config import EvalConfig  # noqa: E402
from icwm.eval.harness import run_evaluation  # noqa: E402
from icwm.eval.results import ResultStore  # noqa: E402

SLOW, LONG = pytest.mark.slow, pytest.mark.timeout(600)
HERE = Path(__file__).parent
SRC = HERE.parents[1] / "src"


@pytest.fixture(scope="module")
def local_ray():
    path = os.pathsep.join([str(SRC), str(HERE), os.environ.get("PYTHONPATH", "")])
    env = {"PYTHONPATH": path, "ICWM_FAKE_DIE": "1", "OMP_NUM_THREADS": "1"}
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": env})
    yield
    ray.shutdown()


def _outcomes(path):
    return {r.key: (r.success, r.steps, r.error) for r in ResultStore(path).records()}


@SLOW
@LONG
def test_ray_gives_the_local_executors_results_and_resumes(tmp_path, local_ray):
    smoke = PRESETS["expert-smoke"]
    local = run_evaluation(
        dataclasses.replace(smoke, out=str(tmp_path / "local.jsonl")), show_progress=False
    )
    n_tasks = len({r.task for r in ResultStore(local).records()})
    ray_out = tmp_path / "ray.jsonl"
    # A first, shorter Ray run, then the full preset resumes from its file.
    part = dataclasses.replace(smoke, executor="ray", episodes=2, out=str(ray_out))
    run_evaluation(part, show_progress=False)
    first = ray_out.read_text().splitlines()
    assert len(first) == n_tasks * 2 * 2  # tasks x 2 views x 2 episodes
    run_evaluation(dataclasses.replace(part, episodes=smoke.episodes), show_progress=False)
    lines = ray_out.read_text().splitlines()
    assert lines[: len(first)] == first  # kept, not re-run
    assert len(lines) == len(ResultStore(local).records()) == n_tasks * 2 * 5
    assert _outcomes(ray_out) == _outcomes(local)
    assert all(ok for ok, _, err in _outcomes(local).values())  # the expert solves reach


@SLOW
@LONG
def test_a_dying_ray_worker_costs_only_its_episode(tmp_path, local_ray, monkeypatch):
    monkeypatch.syspath_prepend(str(HERE))
    import icwm_eval_fakes

    cfg = EvalConfig(
        policy="expert", suite="far", azimuths="30", episodes=6, executor="ray",
        out=str(tmp_path / "r.jsonl"), backend=PluginBackend("icwm_eval_fakes:FakeBackend"),
    )  # fmt: skip
    recs = ResultStore(run_evaluation(cfg, show_progress=False)).records()
    assert sorted(r.episode for r in recs) == list(range(6))
    died = [r.episode for r in recs if r.error]
    assert died == [1]  # episode 1 (target 0.81) kills its worker (ICWM_FAKE_DIE)
    for r in recs:
        if r.error:
            assert "worker process died" in r.error and not r.success
        else:
            assert r.success == icwm_eval_fakes.expert_alone("far", r.episode)


def test_ray_config_errors(tmp_path):
    with pytest.raises(ValueError, match="ray_cpus_per_episode"):
        EvalConfig(policy="expert", executor="ray", ray_cpus_per_episode=0)
