"""Evaluation backends with a perturbed tabletop (distractors, table texture, morphology).

``perturbed_backend(distractors=10)`` is the ``EvalConfig.backend`` of such a tabletop:
a frozen ``PerturbedBackend(base, perturbation)`` config (``icwm.eval.backend``), which
worker processes receive as it is. Morphology is applied to the env (the arm is rebuilt
with those links / that spacer); the harness's records still carry the camera-only psi,
so analyses name the perturbation in the label.

Deprecated for one release: the class names of earlier releases,
``icwm.analysis.backends:Perturbed__d10__tdefault__ls1__sp0`` as a backend string (the
converter in ``icwm.eval.backend_choice`` turns them into the config), and reading such a
name from this module (``getattr(module, "Perturbed__...")``), which returns a factory of
that config with a FutureWarning.
"""

from __future__ import annotations

import warnings

from icwm.eval.backend import PERTURBED_PREFIX, Perturbation, PerturbedBackend, TabletopBackend

PREFIX = PERTURBED_PREFIX

__all__ = ["Perturbation", "PerturbedBackend", "perturbed_backend"]


def perturbed_backend(layout: str = "box", **fields) -> PerturbedBackend:
    """The ``EvalConfig.backend`` of a ``layout`` tabletop with these Perturbation fields."""
    base = TabletopBackend(layout)  # type: ignore[arg-type]
    return PerturbedBackend(base=base, perturbation=Perturbation(**fields))


def __getattr__(name: str):  # PEP 562, deprecated: Perturbed__... names as factories
    if name.startswith(PREFIX + "__"):
        perturbation = Perturbation.parse(name)
        warnings.warn(
            f"{__name__}.{name} is deprecated; use "
            f"perturbed_backend(**dataclasses.asdict({perturbation!r}))",
            FutureWarning,
            stacklevel=2,
        )
        return lambda: PerturbedBackend(perturbation=perturbation)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
