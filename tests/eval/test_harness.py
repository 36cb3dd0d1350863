from pathlib import Path

import numpy as np
import pytest

from icwm.eval.backend import PluginBackend
from icwm.eval.config import EvalConfig
from icwm.eval.harness import run_evaluation
from icwm.eval.results import ResultStore

HERE = Path(__file__).parent


@pytest.fixture
def fakes(monkeypatch):
    monkeypatch.syspath_prepend(str(HERE))
    import icwm_eval_fakes

    icwm_eval_fakes.INTERRUPT.update(after_resets=None, resets=0)
    return icwm_eval_fakes


def _cfg(tmp_path, **kw):
    base = dict(
        policy="expert", suite="near,far", azimuths="30,45", episodes=6, workers=1,
        out=str(tmp_path / "res.jsonl"), backend=PluginBackend("icwm_eval_fakes:FakeBackend"),
    )  # fmt: skip
    base.update(kw)
    return EvalConfig(**base)


def test_expert_through_harness_scores_as_alone(tmp_path, fakes):
    path = run_evaluation(_cfg(tmp_path), show_progress=False)
    recs = ResultStore(path).records()
    assert len(recs) == 2 * 2 * 6
    for r in recs:
        assert r.success == fakes.expert_alone(r.task, r.episode), (r.task, r.episode)
        assert r.error is None and r.model == "expert"
    rate = sum(r.success for r in recs) / len(recs)
    assert 0 < rate < 1  # the fake task is winnable but not always: a real comparison
    assert {r.azimuth_deg for r in recs} == {30.0, 45.0}


def test_resume_after_interruption_counts_each_episode_once(tmp_path, fakes):
    cfg = _cfg(tmp_path)
    fakes.INTERRUPT.update(after_resets=7)  # ^C during the 8th episode
    with pytest.raises(KeyboardInterrupt):
        run_evaluation(cfg, show_progress=False)
    path = Path(cfg.out)
    first = ResultStore(path).records()
    assert len(first) == 7
    with open(path, "ab") as f:  # and a crash mid-write left half a line behind
        f.write(b'{"model": "expert", "task": "ne')
    fakes.INTERRUPT.update(after_resets=None, resets=0)
    run_evaluation(cfg, show_progress=False)
    recs = ResultStore(path).records()
    assert len(recs) == 24 and len({r.key for r in recs}) == 24
    assert recs[:7] == first  # finished episodes were kept, not re-run
    assert fakes.INTERRUPT["resets"] == 24 - 7  # only the missing ones ran
    assert len(path.read_text().splitlines()) == 24  # the torn line was removed
    fakes.INTERRUPT.update(resets=0)
    run_evaluation(cfg, show_progress=False)  # nothing left to do
    assert fakes.INTERRUPT["resets"] == 0
    assert len(ResultStore(path).records()) == 24


def test_crashing_episode_is_recorded_and_run_goes_on(tmp_path, fakes):
    path = run_evaluation(_cfg(tmp_path, suite="crashy,near", azimuths="30"), show_progress=False)
    recs = ResultStore(path).records()
    assert len(recs) == 12
    crashed = [r for r in recs if r.error]
    assert crashed and all(r.task == "crashy" and not r.success for r in crashed)
    assert "simulated physics blow-up" in crashed[0].error
    assert any(r.success for r in recs if r.task == "near")


def test_gifs_for_first_episodes(tmp_path, fakes):
    run_evaluation(_cfg(tmp_path, suite="near", azimuths="30", episodes=3, gif_episodes=1),
                   show_progress=False)  # fmt: skip
    gifs = sorted((tmp_path / "gifs").glob("**/*.gif"))
    assert [g.name for g in gifs] == ["near_az30_ep0.gif"]
    assert gifs[0].read_bytes()[:6] == b"GIF89a"


def test_bad_options_name_valid_choices(tmp_path):
    with pytest.raises(ValueError, match="valid: none, no_actions"):
        _cfg(tmp_path, ablation="nope")
    with pytest.raises(ValueError, match="valid: random, xy, z, r"):
        _cfg(tmp_path, strategy="spiral")
    with pytest.raises(ValueError, match="--checkpoint"):
        EvalConfig()


def test_too_many_episodes_is_an_error(tmp_path, fakes):
    with pytest.raises(ValueError, match="50 fixed initial states"):
        run_evaluation(_cfg(tmp_path, episodes=51), show_progress=False)


@pytest.mark.timeout(120)
def test_worker_processes_and_a_dying_worker(tmp_path, fakes, monkeypatch):
    monkeypatch.setenv("ICWM_FAKE_DIE", "1")  # episode 1 (target 0.81) kills its worker
    cfg = _cfg(tmp_path, suite="far", azimuths="30", episodes=6, workers=2)
    path = run_evaluation(cfg, show_progress=False)
    recs = ResultStore(path).records()
    assert sorted(r.episode for r in recs) == list(range(6))
    died = [r.episode for r in recs if r.error]
    assert died == [1]  # found exactly, the episodes in flight with it were re-run
    for r in recs:
        if r.error:
            assert "worker process died" in r.error and not r.success
        else:
            assert r.success == fakes.expert_alone("far", r.episode)


@pytest.mark.parametrize(("execute_steps", "calls"), [(0, 3), (2, 6), (1, 12)])
def test_execute_steps_replans_after_that_many_actions_of_each_chunk(fakes, execute_steps, calls):
    from icwm.envs.psi import SystemConfig
    from icwm.eval.rollout import EpisodeSpec, RolloutOptions, run_episode
    from icwm.policy.base import Policy

    class Backwards(Policy):  # moves away from the target: never succeeds, runs max_steps
        def __init__(self):
            self.calls = 0

        def predict_action(self, obs, instruction):
            self.calls += 1
            return np.tile(np.array([-1, 0, 0, 0, 0, 0, -1], np.float32), (4, 1))

        def metadata(self):
            return {"variant": "backwards"}

    env = fakes.FakeBackend().make_env("far", SystemConfig(), "keypoints", 64)
    spec = EpisodeSpec("fake", "far", SystemConfig().to_dict(), 0, 0, max_steps=12)
    policy = Backwards()
    out = run_episode(env, policy, spec, "reach", 0, RolloutOptions(execute_steps=execute_steps))
    assert out.error is None and out.steps == 12 and not out.success
    assert policy.calls == calls


def test_camera_distance_and_fov_reach_every_episode(fakes, tmp_path):
    from icwm.eval.harness import RunInfo, episode_specs

    cfg = _cfg(tmp_path, distance=1.1, fovy_deg=30.0, elevation_deg=40.0, episodes=2)
    info = RunInfo(model="expert", variant="expert", n_context=0, obs_mode="keypoints",
                   image_size=64, camera={})  # fmt: skip
    specs = episode_specs(cfg, info, fakes.FakeBackend())
    assert len(specs) == 2 * 2 * 2
    cams = {(s.system.camera.distance, s.system.camera.fovy_deg, s.system.camera.elevation_deg)
            for s in specs}  # fmt: skip
    assert cams == {(1.1, 30.0, 40.0)}
    assert {s.system.camera.azimuth_deg for s in specs} == {30.0, 45.0}
