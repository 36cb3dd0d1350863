"""LIBERO as an evaluation backend: ``icwm eval --checkpoint RUN backend:libero [flags]``.

The protocol of the common LIBERO harnesses (OpenVLA, openpi): every task of the suite,
its fixed initial states (50 per task; ``--episodes 50``), ``--seed 7``, 10 wait steps of
``[0, 0, 0, 0, 0, 0, -1]`` after each reset, the suite's step limit (Spatial 220,
Object 280, Goal 300, Long 520, not counting the wait), replanning after every executed
chunk (the harness's loop), success from the environment.

The wait happens inside ``LiberoEnv.reset`` (``settle_steps``), so leave the harness's
``--wait-steps`` at 0. The settings are the fields of ``LiberoBackend``, a frozen config
that travels to every worker process: ``icwm eval ... backend:libero --backend.wait-steps
10 --backend.render-size 256``. The environment variables of earlier releases
(``ICWM_LIBERO_WAIT_STEPS``, ``ICWM_LIBERO_RENDER_SIZE``, ``ICWM_LIBERO_IMAGE_CONVENTION``,
``ICWM_LIBERO_WRIST``, ``ICWM_LIBERO_LAZY``) still fill the fields left at their defaults,
with a deprecation warning, for one release (``LiberoBackend.with_env_overrides``, applied
once in the main process by ``EvalConfig``).

Cost: only the cameras the policy reads are rendered, at the size it reads, and only on
the steps whose observation is read (replanning, a probe's two ends); see
``benchmarks/bench_libero.py`` for the before/after.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Literal

from icwm.envs.interface import Env
from icwm.envs.psi import SystemConfig
from icwm.errors import UserError
from icwm.eval.backend import TaskSuiteBackend

ImageConvention = Literal["rot180", "upright", "raw"]

# deprecated environment variable -> (LiberoBackend field, parser)
_ENV_VARS = {
    "ICWM_LIBERO_WAIT_STEPS": ("wait_steps", int),
    "ICWM_LIBERO_RENDER_SIZE": ("render_size", int),
    "ICWM_LIBERO_IMAGE_CONVENTION": ("image_convention", str),
    "ICWM_LIBERO_WRIST": ("wrist_camera", lambda v: _flag(v)),
    "ICWM_LIBERO_LAZY": ("lazy_images", lambda v: _flag(v)),
}


def _flag(value: str) -> bool:
    return value.strip().lower() not in ("0", "false", "no", "")


@dataclasses.dataclass(frozen=True)
class LiberoBackend(TaskSuiteBackend):
    """LIBERO's suites with the tabletop backend's interface; tasks are ``suite:index``."""

    task_module = "icwm.envs.libero.suites"  # class attribute, not a field

    wait_steps: int = 10  # no-op steps after each reset (LiberoConfig.settle_steps)
    # 0: the policy's image size (no resize); 256: the harnesses' render-256-resize-224
    render_size: int = 0
    image_convention: ImageConvention = "rot180"  # icwm.envs.libero.camera.IMAGE_CONVENTIONS
    wrist_camera: bool = False  # icwm's policies read the third-person image only
    lazy_images: bool = True  # render an image only when the policy or probing reads it

    def __post_init__(self) -> None:
        if self.image_convention not in ("rot180", "upright", "raw"):
            raise UserError(f"LiberoBackend.image_convention={self.image_convention!r}; "
                            "valid: rot180, upright, raw")  # fmt: skip
        if self.wait_steps < 0 or self.render_size < 0:
            raise UserError(
                f"LiberoBackend: need wait_steps >= 0 and render_size >= 0, got "
                f"{self.wait_steps}, {self.render_size}"
            )

    @property
    def options(self) -> LiberoBackend:
        """The settings (earlier releases kept them in a separate LiberoOptions)."""
        return self

    def with_env_overrides(self, environ=None) -> LiberoBackend:
        """Deprecated: the ``ICWM_LIBERO_*`` variables that are set replace the fields left
        at their defaults (one FutureWarning naming the flags to use instead)."""
        environ = os.environ if environ is None else environ
        defaults, changes = LiberoBackend(), {}
        for var, (field, parse) in _ENV_VARS.items():
            if var in environ and getattr(self, field) == getattr(defaults, field):
                try:
                    changes[field] = parse(environ[var])
                except ValueError as e:
                    raise UserError(f"{var}={environ[var]!r}: {e}") from e
        if not changes:
            return self
        flags = " ".join(f"--backend.{f.replace('_', '-')} {v}" for f, v in changes.items())
        warnings.warn(
            f"the ICWM_LIBERO_* environment variables are deprecated and will be ignored in "
            f"the next release; use the backend's fields instead (icwm eval backend:libero "
            f"{flags})",
            FutureWarning,
            stacklevel=2,
        )
        return dataclasses.replace(self, **changes)

    def make_env(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int) -> Env:
        from icwm.envs.libero.env import shared_env

        # One scene per process, re-aimed per viewpoint: the harness switches cameras
        # often and a rebuild costs ~20 s (close() on it is a no-op).
        return shared_env(self.env_config(task, psi, obs_mode, image_size))

    def env_config(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int):
        """The LiberoConfig of ``make_env``: only the cameras the policy reads, at its size."""
        from icwm.envs.libero.env import LiberoConfig

        return LiberoConfig(
            task=task,
            image_size=image_size,
            render_size=max(self.render_size, image_size),
            lazy_images=self.lazy_images,
            obs_mode=obs_mode,  # type: ignore[arg-type]
            wrist_camera=self.wrist_camera and obs_mode == "rgb",
            image_convention=self.image_convention,
            psi=psi,
            settle_steps=self.wait_steps,
        )

    def expert_for(self, env: Env):
        from icwm.envs.libero.experts import expert_for

        return expert_for(env)


def LiberoOptions(**fields) -> LiberoBackend:  # noqa: N802 - the old class's name
    """Deprecated (one release): the settings are ``LiberoBackend``'s own fields now."""
    warnings.warn(
        "LiberoOptions is deprecated; use LiberoBackend(wait_steps=..., ...)",
        FutureWarning,
        stacklevel=2,
    )
    return LiberoBackend(**fields)
