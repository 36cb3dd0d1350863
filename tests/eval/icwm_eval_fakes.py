"""A tiny deterministic env + backend for harness tests (importable by spawned workers:
tests put this directory on sys.path).

The 'arm' is a point on a line starting at 0; the task is to reach a target drawn from
the initial state. The scripted expert steps 0.1 toward it, so targets beyond
``max_steps * 0.1`` are failures: the expert's score is neither 0 nor 100%.
"""

from __future__ import annotations

import os

import numpy as np

TASKS = {"near": 6, "far": 12, "crashy": 6}  # task -> max steps
INTERRUPT = {"after_resets": None, "resets": 0}  # raise KeyboardInterrupt (simulated ^C)


class FakeEnv:
    def __init__(self, task, psi, obs_mode, image_size):
        self.task, self.psi = task, psi
        self.x, self.target = 0.0, 0.0
        self.objects = {"block": np.array([0.3, 0.2, 0.0])}

    def reset(self, seed=None, init_state=None):
        INTERRUPT["resets"] += 1
        after = INTERRUPT["after_resets"]
        if after is not None and INTERRUPT["resets"] > after:
            raise KeyboardInterrupt
        rng = np.random.default_rng(1000 + int(init_state))
        self.x, self.target = 0.0, float(rng.uniform(0.2, 1.2))
        return self._obs(), {}

    def _obs(self):
        return {"keypoints": np.array([[self.x, self.target]], np.float32)}

    def step(self, action):
        if self.task == "crashy" and self.target > 0.7:
            raise RuntimeError("simulated physics blow-up")
        if os.environ.get("ICWM_FAKE_DIE") and self.target > 0.8:
            os._exit(3)  # a worker process dying without a Python exception
        self.x += 0.1 * float(np.clip(action[0], -1, 1))
        return self._obs(), 0.0, False, False, {}

    def check_success(self):
        return abs(self.x - self.target) < 0.05

    def set_camera(self, camera):
        self.psi = type(self.psi)(camera=camera, morphology=self.psi.morphology)


class Expert:
    def __init__(self, env):
        self.env = env

    def act(self, obs):
        x, target = obs["keypoints"][0]
        return np.array([np.clip((target - x) / 0.1, -1, 1), 0, 0, 0, 0, 0, -1], np.float32)


class FakeBackend:
    def tasks(self, suite):
        names = tuple(t for t in suite.split(","))
        for n in names:
            if n not in TASKS:
                raise ValueError(f"unknown fake task {n!r}")
        return names

    def n_init_states(self, task):
        return 50

    def max_steps(self, task):
        return TASKS[task]

    def instruction(self, task):
        return f"reach ({task})"

    def init_state(self, task, episode):
        return episode

    def make_env(self, task, psi, obs_mode, image_size):
        return FakeEnv(task, psi, obs_mode, image_size)

    def expert_for(self, env):
        return Expert(env)

    def frame(self, env, obs):
        img = np.zeros((16, 16, 3), np.uint8)
        img[:, int(np.clip(env.x, 0, 1.49) * 10)] = 255
        return img


def expert_alone(task, episode):
    """The expert's success run directly, without the harness."""
    backend = FakeBackend()
    env = backend.make_env(task, None, "keypoints", 64)
    obs, _ = env.reset(init_state=episode)
    expert = backend.expert_for(env)
    for _ in range(backend.max_steps(task)):
        obs = env.step(expert.act(obs))[0]
        if env.check_success():
            return True
    return False
