"""LIBERO as an evaluation backend: ``icwm eval --backend icwm.eval.libero_backend:LiberoBackend``.

The protocol of the common LIBERO harnesses (OpenVLA, openpi): every task of the suite,
its fixed initial states (50 per task; ``--episodes 50``), ``--seed 7``, 10 wait steps of
``[0, 0, 0, 0, 0, 0, -1]`` after each reset, the suite's step limit (Spatial 220,
Object 280, Goal 300, Long 520, not counting the wait), replanning after every executed
chunk (the harness's loop), success from the environment.

The wait happens inside ``LiberoEnv.reset`` (``settle_steps``), so leave the harness's
``--wait-steps`` at 0. Everything is configurable through the environment variables
below (a backend is built from its name alone, in every worker process), or by
subclassing ``LiberoBackend`` and overriding ``options``:

- ``ICWM_LIBERO_WAIT_STEPS`` (10), ``ICWM_LIBERO_RENDER_SIZE`` (0: the policy's image
  size; 256 for the harnesses' render-256-resize-224), ``ICWM_LIBERO_IMAGE_CONVENTION``
  (rot180), ``ICWM_LIBERO_WRIST`` (0: icwm's policies read the third-person image only),
  ``ICWM_LIBERO_LAZY`` (1: render an image only when the policy or probing reads it)

Cost: only the cameras the policy reads are rendered, at the size it reads, and only on
the steps whose observation is read (replanning, a probe's two ends); see
``benchmarks/bench_libero.py`` for the before/after.
"""

from __future__ import annotations

import dataclasses
import os

from icwm.envs.psi import SystemConfig
from icwm.eval.backend import TaskSuiteBackend


@dataclasses.dataclass(frozen=True)
class LiberoOptions:
    wait_steps: int = 10
    render_size: int = 0  # 0: the policy's image size (no resize)
    image_convention: str = "rot180"
    wrist_camera: bool = False
    lazy_images: bool = True

    @classmethod
    def from_env(cls) -> LiberoOptions:
        e = os.environ
        return cls(
            wait_steps=int(e.get("ICWM_LIBERO_WAIT_STEPS", cls.wait_steps)),
            render_size=int(e.get("ICWM_LIBERO_RENDER_SIZE", cls.render_size)),
            image_convention=e.get("ICWM_LIBERO_IMAGE_CONVENTION", cls.image_convention),
            wrist_camera=_flag(e.get("ICWM_LIBERO_WRIST", "0")),
            lazy_images=_flag(e.get("ICWM_LIBERO_LAZY", "1")),
        )


def _flag(value: str) -> bool:
    return value.strip().lower() not in ("0", "false", "no", "")


class LiberoBackend(TaskSuiteBackend):
    """The tabletop backend's interface over LIBERO; tasks are ``suite:index``."""

    task_module = "icwm.envs.libero.suites"

    def __init__(self, options: LiberoOptions | None = None) -> None:
        self.options = options or LiberoOptions.from_env()

    def make_env(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int):
        from icwm.envs.libero.env import shared_env

        # One scene per process, re-aimed per viewpoint: the harness switches cameras
        # often and a rebuild costs ~20 s (close() on it is a no-op).
        return shared_env(self.env_config(task, psi, obs_mode, image_size))

    def env_config(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int):
        """The LiberoConfig of ``make_env``: only the cameras the policy reads, at its size."""
        from icwm.envs.libero.env import LiberoConfig

        o = self.options
        return LiberoConfig(
            task=task,
            image_size=image_size,
            render_size=max(o.render_size, image_size),
            lazy_images=o.lazy_images,
            obs_mode=obs_mode,  # type: ignore[arg-type]
            wrist_camera=o.wrist_camera and obs_mode == "rgb",
            image_convention=o.image_convention,
            psi=psi,
            settle_steps=o.wait_steps,
        )

    def expert_for(self, env):
        from icwm.envs.libero.experts import expert_for

        return expert_for(env)
