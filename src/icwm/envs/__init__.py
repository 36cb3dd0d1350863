"""icwm.envs: simulators with a configurable system configuration psi.

``make_env("tabletop", task=..., ...)`` builds the MuJoCo tabletop (``tabletop.py``);
other simulators (LIBERO) register a lazily imported factory in ``ENV_FACTORIES``.
Every env built here offers ``icwm.envs.interface.Env`` (the one declared interface).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from icwm.envs.interface import Env

from icwm.io import load_attr

# Headless rendering by default; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

# name -> "module:factory"; a factory takes keyword arguments and returns an env.
ENV_FACTORIES: dict[str, str] = {
    "tabletop": "icwm.envs.tabletop:make_tabletop",
    "libero": "icwm.envs.libero.env:make_libero",
}


def register_env(name: str, target: str) -> None:
    """Register ``"module:factory"`` under ``name`` (imported on first use)."""
    ENV_FACTORIES[name] = target


def make_env(name: str = "tabletop", **kwargs: Any) -> Env:
    """Build an env by registry name; kwargs go to its factory (tabletop: the fields of
    ``TabletopConfig``)."""
    if name not in ENV_FACTORIES:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(sorted(ENV_FACTORIES))}")
    return load_attr(ENV_FACTORIES[name], f"env {name!r}", wrap=False)(**kwargs)
