"""Where the harness gets tasks and envs from: a backend, chosen by a frozen config.

A backend config is a frozen dataclass that holds every setting of its envs and builds
them itself (``make_env``), so worker processes (the local pool, Ray) receive the config,
pickled, and nothing else. ``EvalConfig.backend`` holds one of
``icwm.eval.backend_choice.BackendConfig`` (tyro shows them as ``backend:tabletop``,
``backend:perturbed``, ``backend:libero``, ``backend:plugin``):

- ``TabletopBackend(layout)``: the MuJoCo tabletop (``icwm.envs.tabletop``)
- ``PerturbedBackend(base, perturbation)``: that tabletop with distractors, another
  table texture or another arm (``Perturbation``)
- ``LiberoBackend(...)`` (``icwm.eval.libero_backend``): LIBERO's suites
- ``PluginBackend(target)``: any ``module:Class`` built with no arguments (tests' fakes)

``config.build()`` is the object the harness calls (``tasks``, ``n_init_states``,
``max_steps``, ``instruction``, ``init_state``, ``make_env``, ``expert_for``, ``frame``);
the built-in configs are their own backend.
"""

from __future__ import annotations

import dataclasses
import importlib
import warnings
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

from icwm.envs.interface import Env
from icwm.envs.psi import Morphology, SystemConfig
from icwm.errors import UserError
from icwm.hashing import not_hashed

Layout = Literal["box", "disc"]  # TabletopConfig.layout (icwm.envs.tasks.LAYOUTS)


class TaskSuiteBackend:
    """What every built-in backend shares: tasks come from a module with
    ``resolve_tasks``, ``init_states`` and ``get_task`` (``icwm.envs.tasks``,
    ``icwm.envs.libero.suites``); subclasses name that module (``task_module``, a plain
    class attribute) and build the env and the expert."""

    task_module = "icwm.envs.tasks"

    def build(self) -> TaskSuiteBackend:
        """The backend object the harness calls: a built-in config is its own."""
        return self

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

    def frame(self, env: Env, obs) -> np.ndarray:
        """[H, W, 3] uint8 of the evaluation camera, for GIFs (keypoint runs too)."""
        if isinstance(obs, Mapping) and "image" in obs:  # a dict, or a LazyObs
            return np.asarray(obs["image"])
        return env.render_views([env.psi.camera], "rgb")[0]


@dataclasses.dataclass(frozen=True)
class TabletopBackend(TaskSuiteBackend):
    """The MuJoCo tabletop (``icwm.envs.tabletop``)."""

    # box: objects in the workspace box; disc: in a disc around the camera orbit's
    # centre, the home TCP above it
    layout: Layout = "box"
    # Images render only when the policy or probing reads them (one frame per replanning,
    # one per clip end): the same episodes, 1.77x less CPU (benchmarks/bench_lazy_images.py). False
    # renders every step, as data collection does.
    lazy_images: bool = not_hashed(True, shown=False)

    def __post_init__(self) -> None:
        if self.layout not in ("box", "disc"):
            raise UserError(f"TabletopBackend.layout={self.layout!r}; valid: box, disc")

    def make_env(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int) -> Env:
        from icwm.envs.tabletop import TabletopConfig, TabletopEnv

        return TabletopEnv(
            TabletopConfig(
                task=task,
                image_size=image_size,
                obs_mode=obs_mode,
                psi=psi,
                layout=self.layout,
                lazy_images=self.lazy_images,
            )  # fmt: skip
        )

    def expert_for(self, env: Env):
        from icwm.envs.experts import expert_for

        return expert_for(env)


def TabletopDiscBackend() -> TabletopBackend:  # noqa: N802 - the old class's name
    """Deprecated (one release): ``TabletopBackend(layout="disc")``."""
    warnings.warn(
        'TabletopDiscBackend is deprecated; use TabletopBackend(layout="disc")',
        FutureWarning,
        stacklevel=2,
    )
    return TabletopBackend(layout="disc")


PERTURBED_PREFIX = "Perturbed"  # of the deprecated class names (Perturbation.name)


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """What ``PerturbedBackend`` changes in the tabletop: distractor objects, the table's
    texture, and the arm (link length scale, a flange spacer the controller does not know)."""

    distractors: int = 0
    table_texture: str = "default"  # icwm.envs.scene.TABLE_TEXTURES
    link_scale: float = 1.0
    spacer_m: float = 0.0

    def __post_init__(self) -> None:
        from icwm.envs.scene import MAX_DISTRACTORS, TABLE_TEXTURES

        Morphology(self.link_scale, self.spacer_m)  # validates the ranges
        if self.table_texture not in TABLE_TEXTURES:
            raise UserError(f"unknown table_texture {self.table_texture!r}; valid: "
                            f"{', '.join(TABLE_TEXTURES)}")  # fmt: skip
        if not 0 <= self.distractors <= MAX_DISTRACTORS:
            raise UserError(f"distractors must be in [0, {MAX_DISTRACTORS}]")

    @property
    def name(self) -> str:
        """The deprecated class-name encoding, ``Perturbed__d10__tdefault__ls1__sp0``."""
        return (f"{PERTURBED_PREFIX}__d{self.distractors}__t{self.table_texture}"
                f"__ls{self.link_scale:g}__sp{self.spacer_m:g}")  # fmt: skip

    @classmethod
    def parse(cls, name: str) -> Perturbation:
        """``name`` -> Perturbation; AttributeError if it is not such a name."""
        parts = name.split("__")
        if parts[0] != PERTURBED_PREFIX or len(parts) != 5:
            raise AttributeError(name)
        d, t, ls, sp = parts[1:]
        if not (d[:1] == "d" and t[:1] == "t" and ls[:2] == "ls" and sp[:2] == "sp"):
            raise AttributeError(name)
        return cls(int(d[1:]), t[1:], float(ls[2:]), float(sp[2:]))


@dataclasses.dataclass(frozen=True)
class PerturbedBackend(TaskSuiteBackend):
    """The tabletop of ``base`` with a ``perturbation``. Morphology is applied to the env
    (the arm is rebuilt with those links / that spacer); the harness's records still carry
    the camera-only psi, so analyses name the perturbation in their labels."""

    base: TabletopBackend = TabletopBackend()
    perturbation: Perturbation = Perturbation()

    def make_env(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int) -> Env:
        from icwm.envs.tabletop import TabletopConfig, TabletopEnv

        p = self.perturbation
        psi = dataclasses.replace(psi, morphology=Morphology(p.link_scale, p.spacer_m))
        return TabletopEnv(TabletopConfig(
            task=task, image_size=image_size, obs_mode=obs_mode, psi=psi,
            distractors=p.distractors, table_texture=p.table_texture, layout=self.base.layout,
            lazy_images=self.base.lazy_images,
        ))  # fmt: skip

    def expert_for(self, env: Env):
        return self.base.expert_for(env)


@dataclasses.dataclass(frozen=True)
class PluginBackend:
    """A backend class of your own (or a test's fake), ``module:Class``, built with no
    arguments in every process; it needs the methods listed in this module's docstring."""

    target: str  # e.g. "my_package.sim:MyBackend" (importable by worker processes)

    def __post_init__(self) -> None:
        module, _, attr = self.target.partition(":")
        if not module or not attr:
            raise UserError(f"PluginBackend.target must look like 'module:Class', got "
                            f"{self.target!r}")  # fmt: skip

    def build(self) -> Any:
        module_name, _, attr = self.target.partition(":")
        try:
            cls = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as e:
            raise UserError(
                f"backend {self.target!r} cannot be loaded ({type(e).__name__}: {e})"
            ) from e
        return cls()
