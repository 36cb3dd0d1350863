"""A small deterministic policy for smoke-testing a deployment without a checkpoint.

Its actions are a known function of the probe pool and the observation, so a test (or a
robot integrator) can check that the pool and the frames arrive intact and that sessions
do not see each other's pools:

    actions[t, :6] = mean of the pool's actions over clips and steps (0 without a pool)
    actions[t, 6]  = 2 * mean(observation scaled to [0, 1]) - 1

``delay_ms`` sleeps inside ``predict_action`` to stand in for a model's compute time
(it releases the GIL like a GPU kernel would), for load benchmarks.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from icwm.policy.base import Policy
from icwm.types import ClipPool


def observation_level(obs: np.ndarray) -> float:
    """Mean of an rgb (uint8) or keypoint ([-1, 1]) observation, scaled to [0, 1]."""
    if obs.dtype == np.uint8:
        return float(obs.mean()) / 255.0
    return float(np.clip((obs.mean() + 1.0) / 2.0, 0.0, 1.0))


def expected_actions(pool: ClipPool | None, obs: np.ndarray, chunk_size: int) -> np.ndarray:
    """What ``ContextEchoPolicy.predict_action`` returns: [chunk_size, 7] float32."""
    out = np.zeros((chunk_size, 7), np.float32)
    if pool is not None and len(pool):
        out[:, :6] = pool.actions.reshape(-1, 7)[:, :6].mean(0)
    out[:, 6] = 2.0 * observation_level(obs) - 1.0
    return out


class ContextEchoPolicy(Policy):
    """A ``icwm.policy.base.Policy`` with only the required methods and ``reset`` /
    ``set_context``; every other hook is the base class's no-op."""

    def __init__(
        self,
        obs_mode: str = "rgb",
        obs_shape: tuple[int, ...] = (64, 64, 3),
        chunk_size: int = 5,
        context_size: int = 5,
        clip_steps: int = 4,
        variant: str = "icwm",
        delay_ms: float = 0.0,
    ):
        self.obs_mode = obs_mode
        self.obs_key = {"rgb": "image", "keypoints": "keypoints"}[obs_mode]
        self.obs_shape = tuple(obs_shape)
        self.chunk_size = chunk_size
        self.context_size = context_size
        self.clip_steps = clip_steps
        self.variant = variant
        self.delay_ms = delay_ms
        self.pool: ClipPool | None = None
        self.set_context_calls = 0
        self.predict_calls = 0

    def reset(self) -> None:
        self.predict_calls = 0

    def set_context(self, pool: ClipPool | None) -> None:
        self.pool = pool
        self.set_context_calls += 1

    def predict_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        self.predict_calls += 1
        if self.delay_ms:
            time.sleep(self.delay_ms / 1e3)
        return expected_actions(self.pool, obs[self.obs_key], self.chunk_size)

    def metadata(self) -> dict[str, Any]:
        return {
            "variant": self.variant,
            "obs_mode": self.obs_mode,
            "obs_shape": list(self.obs_shape),
            "chunk_size": self.chunk_size,
            "context_size": self.context_size,
            "clip_steps": self.clip_steps,
            "model": "context-echo (test policy)",
        }
