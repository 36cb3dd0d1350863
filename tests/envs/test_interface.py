"""Both native envs offer the one declared interface (icwm.envs.interface.Env)."""

import numpy as np

from icwm.envs.interface import Env, missing_members
from icwm.envs.libero.env import LiberoEnv  # imports without the LIBERO extra
from icwm.envs.tabletop import TabletopConfig, TabletopEnv


def test_both_envs_declare_every_member_with_the_same_parameters():
    assert missing_members(TabletopEnv) == []
    assert missing_members(LiberoEnv) == []


def test_a_tabletop_instance_is_an_env_and_keeps_the_documented_shapes():
    env = TabletopEnv(TabletopConfig(task="reach_red_block", obs_mode="keypoints"))
    try:
        assert isinstance(env, Env)
        obs, _ = env.reset(init_state=0)
        assert obs["keypoints"].shape[1] == 2 and obs["proprio"].shape == (8,)
        assert env.ee_pose().shape == (7,) and env.home_quat().shape == (4,)
        assert env.tcp_pos().shape == (3,)
        lo, hi = env.workspace_bounds()
        assert lo.shape == hi.shape == (3,) and np.all(lo < hi)
        views = env.render_views([env.psi.camera, env.psi.camera], "keypoints")
        assert views.shape == (2, *obs["keypoints"].shape)
    finally:
        env.close()


def test_missing_members_names_what_differs():
    class Partial:
        task = property(lambda self: "t")
        instruction = "not a property"

        def reset(self, seed=None, state=None):  # renamed parameter
            return {}, {}

        def step(self, action):
            return {}, 0.0, False, False, {}

    problems = dict(p.split(": ", 1) for p in missing_members(Partial))
    assert problems["instruction"] == "should be a property"
    assert problems["reset"].startswith("parameters")
    assert problems["close"] == "missing" and problems["psi"] == "missing"
    assert "step" not in problems and "task" not in problems
    assert not isinstance(Partial(), Env)
