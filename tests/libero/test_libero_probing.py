"""Probing on LIBERO: targets are small tilts of the Panda's own home orientation (which
is far from the identity), and every probe step keeps the tool axis near home's."""

import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO extra not installed (pip install -e '.[libero]')")
pytest.importorskip("robosuite", reason="LIBERO extra not installed (robosuite missing)")

from icwm.envs import make_env  # noqa: E402
from icwm.envs.controller import rot_from_quat  # noqa: E402
from icwm.envs.probe_targets import tool_axis_angle  # noqa: E402
from icwm.envs.probing import (  # noqa: E402
    PROBE_STRATEGIES,
    run_probe,
    sample_probe_target,
    strategy_tilt,
)

pytestmark = pytest.mark.libero


@pytest.fixture(scope="module")
def env():
    e = make_env("libero", task="libero_object:0", obs_mode="keypoints")
    yield e
    e.close()


def test_home_points_down_and_targets_stay_near_it(env):
    env.reset(init_state=0)
    home = rot_from_quat(env.home_quat())
    assert home[2, 2] < -0.95  # the tool axis (local z) points down: far from the identity
    lo, hi = env.workspace_bounds()
    rng = np.random.default_rng(0)
    for strategy in PROBE_STRATEGIES:
        for _ in range(50):
            t = sample_probe_target(lo, hi, env.ee_pose(), strategy, rng, env.home_quat())
            assert tool_axis_angle(rot_from_quat(t[3:]), home) <= strategy_tilt(strategy) + 1e-9


@pytest.mark.parametrize("strategy", PROBE_STRATEGIES)
def test_every_libero_probe_step_keeps_the_tool_axis_near_home(env, strategy):
    env.reset(init_state=1)
    home = rot_from_quat(env.home_quat())
    state, angles, step = env.get_state(), [], env.step

    def recording_step(action):
        out = step(action)
        angles.append(tool_axis_angle(rot_from_quat(env.ee_pose()[3:]), home))
        return out

    env.step = recording_step
    try:
        clips = run_probe(env, n_probes=4, strategy=strategy, rng=np.random.default_rng(3))
    finally:
        del env.step
    assert len(clips) == 4 and len(angles) == 4 * 5
    # OSC tracks orientation loosely while it translates: a few degrees of margin. It
    # also turns ~0.035 rad per step at the probes' 0.25 rad command (measured), so a
    # 5-step probe tilts the tool by ~0.1 rad: it moves, but far less than it is told.
    assert max(angles) <= strategy_tilt(strategy) + 0.1, max(angles)
    if strategy_tilt(strategy):
        assert max(angles) > 0.05
    np.testing.assert_array_equal(env.get_state(), state)  # restored exactly
