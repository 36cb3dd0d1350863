"""The scripted expert wrapped as a Policy, so the evaluation harness (and the server) can
run it like a model: a check that the harness scores the expert as it scores alone."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from icwm.policy.base import Policy


def _default_factory(env):
    from icwm.envs.experts import expert_for

    return expert_for(env)


class ExpertPolicy(Policy):
    """Privileged scripted expert: reads the env's true state, ignores context (the
    base class's ``uses_context`` False, ``set_context`` a no-op, no decode failures).

    ``bind(env)`` attaches the env of the episode (the harness calls it after ``reset``);
    the expert itself is created at the first action, i.e. after the env's reset, so a
    stateful expert plans from the episode's initial layout. ``expert_factory(env)``
    returns an expert with ``act(obs) -> [7]`` (``icwm.envs.experts.expert_for``'s).
    """

    def __init__(self, expert_factory: Callable[[Any], Any] | None = None) -> None:
        self._factory = expert_factory or _default_factory
        self._env = None
        self._expert = None

    def bind(self, env) -> None:
        self._env = env
        self._expert = None

    def reset(self) -> None:
        self._expert = None

    def predict_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """-> [1, 7]: one step, so the harness replans (re-asks the expert) every step."""
        if self._env is None:
            raise RuntimeError("ExpertPolicy needs bind(env) before predict_action")
        if self._expert is None:
            self._expert = self._factory(self._env)
        return np.asarray(self._expert.act(obs), dtype=np.float32).reshape(-1, 7)

    def metadata(self) -> dict[str, Any]:
        return {"variant": "expert", "n_context": 0, "chunk_size": 1}
