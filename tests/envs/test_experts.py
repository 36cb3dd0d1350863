import numpy as np
import pytest

from icwm.envs import make_env
from icwm.envs.experts import expert_for, run_expert_episode
from icwm.envs.tasks import SUITES


def _success_rate(task: str, seeds: range) -> float:
    env = make_env(task=task, obs_mode="keypoints")
    wins = [run_expert_episode(env, seed)[0] for seed in seeds]
    return float(np.mean(wins))


def test_pick_place_expert_grasps_by_friction():
    # One quick episode in the default suite: the grasp must lift the block off the table.
    env = make_env(task="put_red_block_on_plate", obs_mode="keypoints")
    expert = expert_for(env)
    env.reset(seed=0)
    expert.reset()
    lifted = 0.0
    for _ in range(env.max_steps):
        _, _, terminated, _, _ = env.step(expert.act(env))
        lifted = max(lifted, env.object_poses()["red_block"][2])
        if terminated:
            break
    assert terminated and lifted > 0.08


@pytest.mark.slow
@pytest.mark.parametrize("family", ["reach", "push", "pick_place"])
def test_experts_reach_95_percent(family):
    for task in SUITES[family]:
        assert _success_rate(task, range(100, 140)) >= 0.95, task
