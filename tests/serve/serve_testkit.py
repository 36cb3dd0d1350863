"""Test kit for tests/serve: a served ContextEchoPolicy on loopback and a numpy point robot.
(conftest.py puts this folder on sys.path, since pytest's importlib mode does not.)"""

from __future__ import annotations

import numpy as np

from icwm.serve.echo_policy import ContextEchoPolicy
from icwm.serve.server import PolicyServer, ServerOptions

OBS_SHAPE = (16, 16, 3)


class PointRobot:
    """A robot whose end-effector is a point moving in a box; its image's brightness
    encodes the end-effector x (so clips carry information the echo policy can read)."""

    def __init__(self, lo=(-0.3, -0.3, 0.0), hi=(0.3, 0.3, 0.4)):
        self.lo, self.hi = np.array(lo), np.array(hi)
        self.home_pose = np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
        self.pose = self.home_pose.copy()
        self.moves: list[np.ndarray] = []

    action_scale = (0.05, 0.5)

    def get_observation(self):
        level = np.uint8(round(255 * (self.pose[0] - self.lo[0]) / (self.hi[0] - self.lo[0])))
        return {"image": np.full(OBS_SHAPE, level, np.uint8)}

    def move_ee_delta(self, action):
        action = np.asarray(action)
        assert action.shape == (7,) and np.abs(action).max() <= 1.0
        self.moves.append(action)
        self.pose[:3] += action[:3] * self.action_scale[0]
        self.pose[3:] += action[3:6] * self.action_scale[1]

    def home(self):
        self.pose = self.home_pose.copy()

    def ee_pose(self):
        return self.pose.copy()

    def workspace_box(self):
        return self.lo, self.hi


def make_server(**options) -> PolicyServer:
    """A PolicyServer around a ContextEchoPolicy on 127.0.0.1, any free port."""
    policy = ContextEchoPolicy(obs_shape=OBS_SHAPE, chunk_size=5, clip_steps=3)
    opts = ServerOptions(host="127.0.0.1", port=0, ping_interval_s=None, **options)
    return PolicyServer(policy, opts)
