"""Where the harness gets tasks and envs from: the MuJoCo tabletop (``icwm.envs``).

A backend is any class with these methods; ``EvalConfig.backend`` names it as
``module:Class`` so worker processes can import it (tests plug in a tiny fake env).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from icwm.envs.psi import SystemConfig


class TaskSuiteBackend:
    """What every backend shares: tasks come from a module with ``resolve_tasks``,
    ``init_states`` and ``get_task`` (``icwm.envs.tasks``, ``icwm.envs.libero.suites``);
    subclasses name that module and build the env and the expert."""

    task_module = "icwm.envs.tasks"

    def _tasks(self):
        return importlib.import_module(self.task_module)

    def tasks(self, suite: str) -> tuple[str, ...]:
        return self._tasks().resolve_tasks(suite)

    def n_init_states(self, task: str) -> int:
        return len(self._tasks().init_states(task))

    def max_steps(self, task: str) -> int:
        return self._tasks().get_task(task).max_steps

    def instruction(self, task: str) -> str:
        return self._tasks().get_task(task).instruction

    def init_state(self, task: str, episode: int) -> Any:
        return episode  # env.reset(init_state=i) picks the task's i-th fixed initial state

    def frame(self, env, obs) -> np.ndarray:
        """[H, W, 3] uint8 of the evaluation camera, for GIFs (keypoint runs too)."""
        if isinstance(obs, Mapping) and "image" in obs:  # a dict, or LIBERO's LazyObs
            return np.asarray(obs["image"])
        return env.render_views([env.psi.camera], "rgb")[0]


class TabletopBackend(TaskSuiteBackend):
    layout = "box"  # TabletopConfig.layout

    def make_env(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int):
        from icwm.envs.tabletop import TabletopConfig, TabletopEnv

        return TabletopEnv(
            TabletopConfig(
                task=task, image_size=image_size, obs_mode=obs_mode, psi=psi, layout=self.layout
            )
        )

    def expert_for(self, env):
        from icwm.envs.experts import expert_for

        return expert_for(env)


class TabletopDiscBackend(TabletopBackend):
    """The tabletop with objects in a disc around the camera orbit's centre, the home TCP
    above it (``layout="disc"``)."""

    layout = "disc"
