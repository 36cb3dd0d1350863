"""``EvalConfig.backend``: the union of backend configs, and the converter from the old strings.

``BackendConfig`` is a ``typing.Union`` of frozen dataclasses; tyro shows it as
subcommands of ``icwm eval`` (``backend:tabletop`` by default)::

    icwm eval --checkpoint RUN backend:tabletop --backend.layout disc
    icwm eval --checkpoint RUN backend:perturbed --backend.perturbation.distractors 10
    icwm eval --checkpoint RUN --suite libero_spatial backend:libero --backend.render-size 256
    icwm eval --checkpoint RUN backend:plugin --backend.target my_pkg.sim:MyBackend

Deprecated for one release (each gives a FutureWarning naming the replacement): a
``"module:Class"`` string as ``EvalConfig(backend=...)`` or as ``--backend STR``, the
``ICWM_LIBERO_*`` environment variables, and the ``Perturbed__d10__...`` class names of
``icwm.analysis.backends``. ``normalize_backend`` turns each into the config it meant.
"""

from __future__ import annotations

import warnings
from typing import Annotated, Any, Union

import tyro

from icwm.errors import UserError
from icwm.eval.backend import (
    PERTURBED_PREFIX,
    Perturbation,
    PerturbedBackend,
    PluginBackend,
    TabletopBackend,
)
from icwm.eval.libero_backend import LiberoBackend
from icwm.hashing import hashed_fields

BackendConfig = Union[  # noqa: UP007 - tyro reads the Annotated members of a typing.Union
    Annotated[TabletopBackend, tyro.conf.subcommand("tabletop")],
    Annotated[PerturbedBackend, tyro.conf.subcommand("perturbed")],
    Annotated[LiberoBackend, tyro.conf.subcommand("libero")],
    Annotated[PluginBackend, tyro.conf.subcommand("plugin")],
]
BACKEND_TYPES = (TabletopBackend, PerturbedBackend, LiberoBackend, PluginBackend)

# The strings of earlier releases -> (config, how to write it now)
_KNOWN: dict[str, tuple[Any, str]] = {
    "icwm.eval.backend:TabletopBackend": (TabletopBackend(), "TabletopBackend() (CLI: default)"),
    "icwm.eval.backend:TabletopDiscBackend": (
        TabletopBackend(layout="disc"),
        "TabletopBackend(layout='disc') (CLI: backend:tabletop --backend.layout disc)",
    ),
    "icwm.eval.libero_backend:LiberoBackend": (
        LiberoBackend(),
        "LiberoBackend() (CLI: backend:libero)",
    ),
}
_ANALYSIS_MODULE = "icwm.analysis.backends"  # where the Perturbed__ names were decoded


def backend_from_spec(spec: str) -> Any:
    """The config an old ``module:Class`` string meant, with a FutureWarning that names
    the replacement (a class of your own becomes a ``PluginBackend``)."""
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise UserError(
            f"backend must be a backend config ({', '.join(t.__name__ for t in BACKEND_TYPES)})"
            f" or, deprecated, a 'module:Class' string; got {spec!r}"
        )
    if spec in _KNOWN:
        config, now = _KNOWN[spec]
    elif module == _ANALYSIS_MODULE and attr.startswith(PERTURBED_PREFIX + "__"):
        try:
            p = Perturbation.parse(attr)
        except (AttributeError, ValueError) as e:
            raise UserError(f"backend {spec!r} cannot be loaded (not a Perturbed name: {e})") from e
        config = PerturbedBackend(perturbation=p)
        now = (f"PerturbedBackend(perturbation=Perturbation({p.distractors}, "
               f"{p.table_texture!r}, {p.link_scale:g}, {p.spacer_m:g})) (CLI: "
               "backend:perturbed --backend.perturbation.distractors ...)")  # fmt: skip
    else:
        config = PluginBackend(spec)
        now = f"PluginBackend({spec!r}) (CLI: backend:plugin --backend.target {spec})"
    warnings.warn(
        f"a backend given as a 'module:Class' string ({spec!r}) is deprecated and will be "
        f"removed in the next release; use {now}",
        FutureWarning,
        stacklevel=5,  # the code that built the EvalConfig (or called load_backend)
    )
    return config


def normalize_backend(backend: Any, spec: str = "") -> Any:
    """``EvalConfig``'s backend as a config: ``spec`` (the deprecated ``--backend STR``)
    or a string ``backend`` converted, the deprecated LIBERO environment variables
    applied; anything else that is not a backend config is an error naming the choices."""
    if spec:
        backend = backend_from_spec(spec)
    elif isinstance(backend, str):
        backend = backend_from_spec(backend)
    if isinstance(backend, LiberoBackend):
        backend = backend.with_env_overrides()
    if not isinstance(backend, BACKEND_TYPES):
        valid = ", ".join(t.__name__ for t in BACKEND_TYPES)
        raise UserError(f"EvalConfig.backend must be one of {valid}; got {backend!r}")
    return backend


def backend_for(env: str | None, layout: str | None = "box") -> Any | None:
    """The backend config that builds the scenes of ``env`` ("tabletop" in ``layout``, or
    "libero"), the pipeline's and a checkpoint's recorded conditions alike; None: unknown."""
    if env == "libero":
        return LiberoBackend()
    if env == "tabletop" and layout in ("box", "disc"):
        return TabletopBackend(layout)
    return None


def backend_key(backend: Any) -> Any:
    """What a stage hash records for a backend config: the string of earlier releases for
    the configs that had one (so the hashes, and the results, of earlier pipeline runs stay
    valid), else the config's type and fields."""
    for spec, (config, _) in _KNOWN.items():
        if _same_result(backend, config):
            return spec
    if isinstance(backend, PerturbedBackend) and _same_result(backend.base, TabletopBackend()):
        return f"{_ANALYSIS_MODULE}:{backend.perturbation.name}"
    if isinstance(backend, PluginBackend):
        return backend.target
    return {"type": type(backend).__name__, **hashed_fields(backend)}


def _same_result(a: Any, b: Any) -> bool:
    """Same type and the same hashed fields (``not_hashed`` ones, such as
    ``TabletopBackend.lazy_images``, change the speed only)."""
    return type(a) is type(b) and hashed_fields(a) == hashed_fields(b)


def build_backend(backend: Any) -> Any:
    """The object the harness calls, from a backend config (or a deprecated string)."""
    return normalize_backend(backend).build()
