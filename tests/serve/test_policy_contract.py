"""The server against the one Policy contract: a policy with only the required methods is
served (pool, psi, reset, several sessions), and a non-Policy is refused up front."""

from __future__ import annotations

import numpy as np
import pytest

from icwm.client import PolicyClient
from icwm.envs.psi import SystemConfig
from icwm.policy.base import Policy
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread
from support.serve_testkit import OBS_SHAPE

IMAGE = np.full(OBS_SHAPE, 102, np.uint8)


class Minimal(Policy):
    """predict_action and metadata only; answers with its observation's mean level."""

    def predict_action(self, obs, instruction):
        return np.full((3, 7), obs["image"].mean() / 255.0, np.float32)

    def metadata(self):
        return {"variant": "mv", "obs_mode": "rgb", "obs_shape": list(OBS_SHAPE),
                "chunk_size": 3, "context_size": 0}  # fmt: skip


def pool(m=2, k=4):
    z = np.zeros((m, *OBS_SHAPE), np.uint8)
    return z, np.zeros((m, k, 7), np.float32), z


def test_a_policy_without_optional_hooks_is_served():
    srv = PolicyServer(Minimal(), ServerOptions(port=0, ping_interval_s=None))
    with ServerThread(srv) as url:
        a, b = PolicyClient(url), PolicyClient(url)
        np.testing.assert_allclose(a.infer({"image": IMAGE}, "x"), 0.4, atol=1e-6)
        # probe pool with psi: set_system and set_context are the base class's no-ops
        a.send_pool(*pool(), psi=SystemConfig().with_azimuth(30.0).to_dict())
        for _ in range(3):  # probe_frame streaming installs lazily at the next infer
            b.request({"type": "probe_frame", "obs": IMAGE})
            b.request({"type": "probe_frame", "obs": IMAGE, "action": np.zeros(7, np.float32),
                       "clip_end": True})  # fmt: skip
        for c in (a, b):
            np.testing.assert_allclose(c.infer({"image": IMAGE}, "x"), 0.4, atol=1e-6)
            assert c.reset(clear_pool=True)["pool_size"] == 0
            c.close()
        assert srv.stats["faults"] == 0


def test_a_non_policy_is_refused_with_the_fix():
    class DuckTyped:
        def predict_action(self, obs, instruction):
            return np.zeros((1, 7), np.float32)

        def metadata(self):
            return Minimal().metadata()

    with pytest.raises(TypeError, match=r"icwm\.policy\.base\.Policy, got DuckTyped.*subclass"):
        PolicyServer(DuckTyped(), ServerOptions(port=0, ping_interval_s=None))
