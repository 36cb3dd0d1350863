"""Which fields of a config a result depends on, marked on the fields themselves.

A job's config (collect, render, train, eval, ...) holds settings that change what it
computes and settings that only change where it writes or how fast it runs (``out``,
``workers``, ``ckpt_every``). The pipeline caches every stage by the hash of the first
kind (``icwm.pipeline.stages``); a field says which kind it is with its metadata::

    out: str = not_hashed("runs/x")              # where: never in the hash
    random_crop: int = hashed_if_set(0)          # added later: at its default, left out
    distance: float = hashed_as("camera_distance", 1.3)  # renamed: hashed by its old name

``hashed_fields(cfg)`` is the dict those markers leave: every stage hashed before the
markers existed keeps its hash. A nested config (``TrainConfig.model``,
``ModelConfig.small``) is read the same way, so a field added to it later can be marked
too; one without markers gives exactly ``dataclasses.asdict``'s dict.
"""

from __future__ import annotations

import dataclasses
from typing import Any

HASH = "icwm.hash"  # metadata key: "no" | "if_set" | ("as", old_name)


def not_hashed(default: Any = dataclasses.MISSING, *, shown: bool = True) -> Any:
    """A field that changes where or how fast a job runs, not its result. shown=False
    leaves it out of the repr (which reports and analyses print to name a config)."""
    return dataclasses.field(default=default, repr=shown, metadata={HASH: "no"})


def hashed_if_set(default: Any) -> Any:
    """A field added after results were hashed: at ``default`` it is left out, so those
    results stay valid; any other value is hashed."""
    return dataclasses.field(default=default, metadata={HASH: "if_set"})


def hashed_as(old_name: str, default: Any = dataclasses.MISSING) -> Any:
    """A renamed field, hashed under the name it had when results were hashed."""
    return dataclasses.field(default=default, metadata={HASH: ("as", old_name)})


def hash_marker(f: dataclasses.Field) -> Any:
    """The field's marker: None (hashed as is), "no", "if_set" or ("as", old name)."""
    return f.metadata.get(HASH)


def hashed_fields(cfg: Any) -> dict[str, Any]:
    """``dataclasses.asdict(cfg)`` without the fields its markers leave out."""
    whole = dataclasses.asdict(cfg)
    out = {}
    for f in dataclasses.fields(cfg):
        marker, value = hash_marker(f), getattr(cfg, f.name)
        if marker == "no" or (marker == "if_set" and value == f.default):
            continue
        nested = dataclasses.is_dataclass(value) and not isinstance(value, type)
        out[marker[1] if isinstance(marker, tuple) else f.name] = (
            hashed_fields(value) if nested else whole[f.name]
        )
    return out


def unhashed_names(cls: type) -> tuple[str, ...]:
    """Names of the fields of ``cls`` that are never hashed (for messages and tests)."""
    return tuple(f.name for f in dataclasses.fields(cls) if hash_marker(f) == "no")
