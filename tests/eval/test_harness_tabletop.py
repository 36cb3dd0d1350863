"""The harness on the real MuJoCo tabletop: the scripted expert scores through it as it
does alone; a model checkpoint runs end to end; false context probes under psi + 180."""

import numpy as np
import pytest

from icwm import cli
from icwm.envs.experts import expert_for
from icwm.envs.psi import SystemConfig
from icwm.envs.tabletop import TabletopConfig, TabletopEnv
from icwm.envs.tasks import get_task
from icwm.eval.config import EvalConfig
from icwm.eval.harness import run_evaluation
from icwm.eval.results import ResultStore
from icwm.eval.rollout import EpisodeSpec, RolloutOptions, probe_context

TASKS = "reach_red_block,push_red_block_to_purple_zone,put_red_block_on_plate"


def expert_alone(task, azimuth, episode):
    """The expert with its own loop, as a data collector would run it."""
    psi = SystemConfig().with_azimuth(azimuth)
    env = TabletopEnv(TabletopConfig(task=task, obs_mode="keypoints", image_size=64, psi=psi))
    obs, _ = env.reset(init_state=episode)
    expert = expert_for(env)
    for step in range(get_task(task).max_steps):
        obs = env.step(expert.act(obs))[0]
        if env.check_success():
            return True, step + 1
    return False, get_task(task).max_steps


def test_expert_through_harness_matches_expert_alone(tmp_path):
    cfg = EvalConfig(policy="expert", suite=TASKS, azimuths="30,225", episodes=2, workers=1,
                     out=str(tmp_path / "r.jsonl"))  # fmt: skip
    recs = ResultStore(run_evaluation(cfg, show_progress=False)).records()
    assert len(recs) == 3 * 2 * 2
    for r in recs:
        assert (r.success, r.steps) == expert_alone(r.task, r.azimuth_deg, r.episode), r
        assert r.error is None
    assert {r.split for r in recs} == {"seen", "unseen"}


def test_false_context_probes_under_the_rotated_camera():
    from icwm.policy.icwm_policy import ModelPolicy
    from support.policy_toys import tiny_model, tokenizer

    psi = SystemConfig().with_azimuth(45)
    env = TabletopEnv(TabletopConfig(task="reach_red_block", obs_mode="keypoints", psi=psi))
    env.reset(init_state=0)
    spec = EpisodeSpec("reach", "reach_red_block", psi.to_dict(), 0, 7, 80)
    policy = ModelPolicy(tiny_model(), tokenizer())
    rotated = psi.rotated(180)
    expected_first = env.keypoints(rotated.camera)
    pool = probe_context(env, policy, spec, RolloutOptions(ablation="false_context", n_probes=3),
                         np.random.default_rng(0))  # fmt: skip
    assert SystemConfig.from_dict(pool.psi).camera.azimuth_deg == 225.0
    np.testing.assert_allclose(pool.start_obs[0], expected_first, atol=1e-6)
    assert env.psi == psi  # the camera is back where the task is evaluated
    true_pool = probe_context(env, policy, spec, RolloutOptions(n_probes=3),
                              np.random.default_rng(0))  # fmt: skip
    np.testing.assert_allclose(true_pool.start_obs[0], env.keypoints(psi.camera), atol=1e-6)
    assert not np.allclose(true_pool.start_obs, pool.start_obs)


def test_checkpoint_end_to_end_through_cli(tmp_path, capsys):
    import torch

    from support.policy_toys import write_checkpoint

    torch.set_num_threads(1)
    run_dir = write_checkpoint(tmp_path / "run")
    out = tmp_path / "eval" / "icwm.jsonl"
    cli.main(["eval", "--checkpoint", str(run_dir), "--suite", "reach_red_block",
              "--azimuths", "45", "--episodes", "1", "--workers", "1", "--max-steps", "10",
              "--n-probes", "4", "--out", str(out)])  # fmt: skip
    (r,) = ResultStore(out).records()
    assert r.error is None, r.error
    assert r.variant == "icwm" and r.n_context == 3 and 0 < r.steps <= 10
    assert r.decode_failures >= 0 and r.checkpoint == str(run_dir)
    cli.main(["report", "--results", str(out), "--out-dir", str(tmp_path / "rep"), "--no-figures"])
    text = capsys.readouterr().out
    assert "| icwm |" in text and "Unseen avg" in text


@pytest.mark.slow
def test_expert_in_worker_processes_on_all_views(tmp_path):
    cfg = EvalConfig(policy="expert", suite="reach", azimuths="all", episodes=3, workers=2,
                     out=str(tmp_path / "r.jsonl"))  # fmt: skip
    recs = ResultStore(run_evaluation(cfg, show_progress=False)).records()
    assert len(recs) == 4 * 14 * 3
    for r in recs[:12]:
        assert (r.success, r.steps) == expert_alone(r.task, r.azimuth_deg, r.episode)


def test_lazy_images_play_the_same_episode_with_a_frame_per_chunk():
    """The backend's default (lazy_images) renders what probing and the policy read, and
    nothing else; every action of the episode is the same as with a frame every step."""
    from icwm.eval.backend import TabletopBackend
    from icwm.eval.rollout import run_episode
    from icwm.policy.icwm_policy import ModelPolicy
    from support.policy_toys import tiny_model, tokenizer

    psi = SystemConfig().with_azimuth(135)
    spec = EpisodeSpec("reach", "reach_red_block", psi.to_dict(), 3, 7, 23)
    runs = {}
    for lazy in (False, True):
        env = TabletopBackend(lazy_images=lazy).make_env("reach_red_block", psi, "rgb", 64)
        assert env.cfg.lazy_images is lazy
        renders, actions = [], []

        def render(*a, _render=env._views.render, _renders=renders, **k):
            _renders.append(1)
            return _render(*a, **k)

        def step(act, _step=env.step, _actions=actions):
            _actions.append(np.array(act))
            return _step(act)

        env._views.render, env.step = render, step
        policy = ModelPolicy(tiny_model(obs_mode="rgb", image_size=64), tokenizer())
        out = run_episode(env, policy, spec, "reach the red block", 3, RolloutOptions(n_probes=4))
        assert out.error is None
        runs[lazy] = (out.success, out.steps, np.stack(actions), len(renders))
    (s0, n0, a0, r0), (s1, n1, a1, r1) = runs[False], runs[True]
    assert (s0, n0) == (s1, n1) and n1 == 23
    np.testing.assert_array_equal(a0, a1)  # probes' and the policy's actions alike
    assert r0 == 3 + 4 * 5 + 23  # two resets, probing's first frame, every step
    assert r1 == 1 + 4 + 5  # probing's first frame and clip ends; one frame per chunk of 5
    assert TabletopBackend().lazy_images
