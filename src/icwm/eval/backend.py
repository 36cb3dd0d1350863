"""Where the harness gets tasks and envs from: the MuJoCo tabletop (``icwm.envs``).

A backend is any class with these methods; ``EvalConfig.backend`` names it as
``module:Class`` so worker processes can import it (tests plug in a tiny fake env).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icwm.envs.psi import SystemConfig


class TabletopBackend:
    def tasks(self, suite: str) -> tuple[str, ...]:
        from icwm.envs.tasks import resolve_tasks

        return resolve_tasks(suite)

    def n_init_states(self, task: str) -> int:
        from icwm.envs.tasks import init_states

        return len(init_states(task))

    def max_steps(self, task: str) -> int:
        from icwm.envs.tasks import get_task

        return get_task(task).max_steps

    def instruction(self, task: str) -> str:
        from icwm.envs.tasks import get_task

        return get_task(task).instruction

    def init_state(self, task: str, episode: int) -> Any:
        return episode  # TabletopEnv.reset(init_state=i) picks the task's i-th fixed layout

    def make_env(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int):
        from icwm.envs.tabletop import TabletopConfig, TabletopEnv

        return TabletopEnv(
            TabletopConfig(task=task, image_size=image_size, obs_mode=obs_mode, psi=psi)
        )

    def expert_for(self, env):
        from icwm.envs.experts import expert_for

        return expert_for(env)

    def frame(self, env, obs) -> np.ndarray:
        """[H, W, 3] uint8 of the evaluation camera, for GIFs (keypoint runs too)."""
        if isinstance(obs, dict) and "image" in obs:
            return np.asarray(obs["image"])
        return env.render_views([env.psi.camera], "rgb")[0]
