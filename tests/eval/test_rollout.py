"""run_episode against the one Policy contract: a policy with only the required methods
runs, and the optional hooks are called in icwm.policy.base's order."""

from pathlib import Path

import numpy as np
import pytest

from icwm.envs.psi import SystemConfig
from icwm.eval.rollout import EpisodeSpec, RolloutOptions, run_episode
from icwm.policy.base import Policy
from icwm.types import ClipPool

HERE = Path(__file__).parent
TOWARD = np.array([1, 0, 0, 0, 0, 0, -1], np.float32)


@pytest.fixture
def env(monkeypatch):
    monkeypatch.syspath_prepend(str(HERE))
    import icwm_eval_fakes

    icwm_eval_fakes.INTERRUPT.update(after_resets=None, resets=0)
    return icwm_eval_fakes.FakeBackend().make_env("far", SystemConfig(), "keypoints", 64)


def spec(max_steps: int = 12) -> EpisodeSpec:
    psi = SystemConfig().with_azimuth(45.0).to_dict()
    return EpisodeSpec("fake", "far", psi, 0, 0, max_steps=max_steps)


class Minimal(Policy):
    """Only what Policy requires: no reset, set_context, reseed, bind, set_system."""

    def predict_action(self, obs, instruction):
        x, target = obs["keypoints"][0]
        return np.tile(TOWARD * np.sign(target - x) + [0, 0, 0, 0, 0, 0, 0], (2, 1))

    def metadata(self):
        return {"variant": "minimal"}


def test_policy_without_optional_hooks_runs_an_episode(env):
    policy = Minimal()
    # The base class supplies every optional hook: nothing needs asking whether it exists.
    assert policy.uses_context is False and policy.decode_failures == 0
    rng = np.random.default_rng(0)
    assert policy.reseed(rng) is None and policy.bind(env) is None
    assert policy.set_system(SystemConfig()) is None and policy.set_context(None) is None
    fork = policy.fork()
    assert type(fork) is Minimal and fork is not policy
    out = run_episode(env, policy, spec(), "reach", 0, RolloutOptions())
    assert out.error is None and out.decode_failures == 0
    assert out.steps > 0  # the fake's target 0 of episode 0 is reachable within 12 steps
    assert out.success == bool(env.check_success())


class Recording(Minimal):
    """Overrides every hook and records the calls (and counts decode failures)."""

    def __init__(self, uses_context: bool):
        self.calls: list[str] = []
        self._uses = uses_context

    @property
    def uses_context(self):
        return self._uses

    def reset(self):
        self.calls.append("reset")

    def reseed(self, rng):
        self.calls.append(f"reseed:{type(rng).__name__}")

    def bind(self, env):
        self.calls.append("bind")

    def set_system(self, psi):
        self.calls.append(f"set_system:{psi.camera.azimuth_deg:g}")

    def probe(self, env, n_probes=20, strategy="random", rng=None, restore=True):
        self.calls.append(f"probe:{n_probes}:{strategy}")
        z = np.zeros((n_probes, 1, 2), np.float32)
        return ClipPool(z, np.zeros((n_probes, 3, 7), np.float32), z, {})

    def set_context(self, pool):
        self.calls.append(f"set_context:{None if pool is None else len(pool)}")

    def predict_action(self, obs, instruction):
        self.decode_failures += 1
        return super().predict_action(obs, instruction)


@pytest.mark.parametrize("uses_context", [False, True])
def test_hooks_are_called_in_the_documented_order(env, uses_context):
    policy = Recording(uses_context)
    opts = RolloutOptions(n_probes=4, strategy="xy")
    out = run_episode(env, policy, spec(), "reach", 0, opts)
    assert out.error is None
    head = ["reset", "reseed:Generator", "bind", "set_system:45"]
    ctx = ["probe:4:xy", "set_context:4"] if uses_context else ["set_context:None"]
    assert policy.calls == head + ctx
    assert out.decode_failures == policy.decode_failures > 0  # per episode, from 0


def test_a_context_policy_without_probe_fails_the_episode_with_a_clear_error(env):
    class NoProbe(Minimal):
        uses_context = property(lambda self: True)

    out = run_episode(env, NoProbe(), spec(), "reach", 0, RolloutOptions())
    assert not out.success and "NoProbe uses context but does not implement probe" in out.error


def test_policy_requires_predict_action_and_metadata():
    class Half(Policy):
        def predict_action(self, obs, instruction):
            return np.zeros((1, 7), np.float32)

    with pytest.raises(TypeError, match="metadata"):
        Half()
