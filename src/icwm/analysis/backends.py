"""Evaluation backends with a perturbed tabletop (distractors, table texture, morphology).

``EvalConfig.backend`` names a backend as ``module:Class`` and every worker process builds
it with no arguments, so the perturbation travels inside the class name:
``perturbed_backend(distractors=10)`` returns
``"icwm.analysis.backends:Perturbed__d10__tdefault__ls1__sp0"``, and this module's
``__getattr__`` turns such a name into a ``TabletopBackend`` subclass. Morphology is
applied to the env (the arm is rebuilt with those links / that spacer); the harness's
records still carry the camera-only psi, so analyses name the perturbation in the label.
"""

from __future__ import annotations

import dataclasses
import functools

from icwm.envs.psi import Morphology, SystemConfig
from icwm.eval.backend import TabletopBackend

PREFIX = "Perturbed"


@dataclasses.dataclass(frozen=True)
class Perturbation:
    distractors: int = 0
    table_texture: str = "default"
    link_scale: float = 1.0
    spacer_m: float = 0.0
    layout: str = "box"  # the unperturbed scene's object placement (the checkpoint's)

    def __post_init__(self) -> None:
        from icwm.envs.scene import MAX_DISTRACTORS, TABLE_TEXTURES

        Morphology(self.link_scale, self.spacer_m)  # validates the ranges
        if self.table_texture not in TABLE_TEXTURES:
            raise ValueError(f"unknown table_texture {self.table_texture!r}; valid: "
                             f"{', '.join(TABLE_TEXTURES)}")  # fmt: skip
        if not 0 <= self.distractors <= MAX_DISTRACTORS:
            raise ValueError(f"distractors must be in [0, {MAX_DISTRACTORS}]")
        if self.layout not in ("box", "disc"):
            raise ValueError(f"unknown layout {self.layout!r}; valid: box, disc")

    @property
    def name(self) -> str:
        return (f"{PREFIX}__d{self.distractors}__t{self.table_texture}"
                f"__ls{self.link_scale:g}__sp{self.spacer_m:g}"
                + ("" if self.layout == "box" else f"__l{self.layout}"))  # fmt: skip

    @classmethod
    def parse(cls, name: str) -> Perturbation:
        parts = name.split("__")
        if parts[0] != PREFIX or len(parts) not in (5, 6):
            raise AttributeError(name)
        d, t, ls, sp = parts[1:5]
        lay = parts[5] if len(parts) == 6 else "lbox"
        if not (d[:1] == "d" and t[:1] == "t" and ls[:2] == "ls" and sp[:2] == "sp"
                and lay[:1] == "l"):  # fmt: skip
            raise AttributeError(name)
        return cls(int(d[1:]), t[1:], float(ls[2:]), float(sp[2:]), lay[1:])


class PerturbedBackend(TabletopBackend):
    perturbation = Perturbation()

    def make_env(self, task: str, psi: SystemConfig, obs_mode: str, image_size: int):
        from icwm.envs.tabletop import TabletopConfig, TabletopEnv

        p = self.perturbation
        psi = dataclasses.replace(psi, morphology=Morphology(p.link_scale, p.spacer_m))
        return TabletopEnv(TabletopConfig(
            task=task, image_size=image_size, obs_mode=obs_mode, psi=psi,
            distractors=p.distractors, table_texture=p.table_texture, layout=p.layout,
        ))  # fmt: skip


@functools.cache
def _backend_class(name: str) -> type[PerturbedBackend]:
    return type(name, (PerturbedBackend,), {"perturbation": Perturbation.parse(name)})


def __getattr__(name: str):  # PEP 562: Perturbed__... names resolve to classes on demand
    if name.startswith(PREFIX + "__"):
        return _backend_class(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def perturbed_backend(**fields) -> str:
    """The ``EvalConfig.backend`` spec of a tabletop with these Perturbation fields."""
    return f"{__name__}:{Perturbation(**fields).name}"
