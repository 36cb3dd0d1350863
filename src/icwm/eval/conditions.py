"""Evaluate a checkpoint under the conditions it was trained for.

A run records its conditions when it trains (``icwm.train.conditions``: tasks, env and
layout, observation mode, image size, camera, executed steps per chunk, probes per
episode). ``resolve_conditions`` fills every EvalConfig field the user left at "the
checkpoint's" (``suite=""``, ``n_probes=None``, ``execute_steps=None``, ``obs_mode=""``,
``image_size=0``, camera fields None, the default backend) from them. A field given
explicitly with another value is an error naming both values, unless
``allow_overrides`` is set; then it is used and listed in ``Resolved.overrides``, which
the harness prints and every analysis report states.

The camera (elevation, distance, field of view) is what an evaluation varies to test new
viewpoints (``icwm analyze sweep``, the pipeline's camera shifts): an explicit camera value
is used without the flag, and listed as an override all the same.

Runs trained before conditions were recorded have no ``conditions.json``: their
conditions are inferred from their saved config, dataset and pipeline config where those
are still on disk, and the library's defaults fill the rest, with a warning naming which.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path
from typing import Any

from icwm.errors import UserError
from icwm.eval.backend import TabletopBackend
from icwm.eval.backend_choice import backend_for, backend_key

# EvalConfig field -> (recorded key, the library default used where nothing is known)
DEFAULTS: dict[str, Any] = {
    "suite": "reach", "backend": TabletopBackend(), "obs_mode": "keypoints",
    "image_size": 64, "elevation_deg": 35.0, "distance": 1.3, "fovy_deg": 45.0,
    "execute_steps": 0, "n_probes": 20,
}  # fmt: skip
# EvalConfig names that differ from the recorded names (conditions.json keeps camera_distance)
RECORDED_KEY = {"suite": "tasks", "distance": "camera_distance"}
CAMERA_FIELDS = ("elevation_deg", "distance", "fovy_deg")
# The values that mean "the checkpoint's" (the backend: its default spec).
UNSET: dict[str, Any] = {"suite": "", "obs_mode": "", "image_size": 0}


class ConditionsMismatch(UserError):
    """An explicit evaluation setting contradicts the checkpoint's training conditions."""


@dataclasses.dataclass(frozen=True)
class Resolved:
    """The conditions one evaluation ran under.

    values: EvalConfig field -> value used; source: field -> "recorded" | "inferred" |
    "default" | "given"; overrides: (field, trained value, value used) for each explicit
    value that differs from the checkpoint's."""

    values: dict[str, Any]
    source: dict[str, str]
    overrides: tuple[tuple[str, Any, Any], ...] = ()

    def describe(self) -> str:
        """One line for logs and report preambles."""
        parts = [f"{k} {v}" + ("" if self.source[k] == "recorded" else f" ({self.source[k]})")
                 for k, v in self.values.items()]  # fmt: skip
        text = "conditions: " + ", ".join(parts)
        if self.overrides:
            text += "; overridden: " + ", ".join(
                f"{f} (trained {a!r}, used {b!r})" for f, a, b in self.overrides
            )
        return text


def _backend_for(rec: dict[str, Any]) -> str | None:
    return backend_for(rec.get("env"), rec.get("layout"))


def recorded_conditions(checkpoint: str | Path) -> tuple[dict[str, Any], str]:
    """(EvalConfig field -> value, "recorded" | "inferred") of a run or checkpoint dir;
    absent fields are unknown."""
    from icwm.train.checkpoint import resolve_checkpoint
    from icwm.train.conditions import read_conditions, training_conditions

    ckpt = resolve_checkpoint(checkpoint)
    rec, how = read_conditions(ckpt), "recorded"
    if rec is None:  # a run from before conditions were recorded
        from icwm.train.config import TrainConfig, config_from_dict

        how = "inferred"
        try:
            cfg = config_from_dict(TrainConfig, json.loads((ckpt / "config.json").read_text()))
            run_dir = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt
            rec = training_conditions(cfg, run_dir)
        except (OSError, ValueError, TypeError, KeyError):
            rec = {}
    out = {f: rec.get(RECORDED_KEY.get(f, f)) for f in DEFAULTS if f != "backend"}
    out["backend"] = _backend_for(rec)
    return {k: v for k, v in out.items() if v is not None}, how


def _differs(name: str, given: Any, trained: Any) -> bool:
    """Whether ``given`` changes what the episodes are from ``trained``: backends by
    ``backend_key`` (a speed-only field such as ``TabletopBackend.lazy_images`` is the
    same backend), other fields by value."""
    if name == "backend":
        return backend_key(given) != backend_key(trained)
    return given != trained


def _unset(cfg: Any, name: str) -> bool:
    if name in UNSET:
        return getattr(cfg, name) == UNSET[name]
    if name == "backend":  # "the checkpoint's" is the field's default spec
        field = next(f for f in dataclasses.fields(cfg) if f.name == "backend")
        return getattr(cfg, name) == field.default
    return getattr(cfg, name) is None


def resolve_conditions(
    cfg: Any, allow_overrides: bool | None = None, in_memory: bool = False
) -> tuple[Any, Resolved]:
    """(``cfg`` with every "the checkpoint's" field filled in, what was used).

    ``cfg`` is an EvalConfig of a model checkpoint (``policy="expert"`` has no training
    conditions: the defaults fill in). ``allow_overrides``: None reads the config's.
    ``in_memory``: the policy was built in this process; a ``cfg.checkpoint`` that names
    no checkpoint on disk then means "no recorded conditions" rather than an error."""
    from icwm.train.checkpoint import CheckpointError

    allow = cfg.allow_overrides if allow_overrides is None else allow_overrides
    rec, how = {}, "default"
    if cfg.policy == "model":
        try:
            rec, how = recorded_conditions(cfg.checkpoint)
        except CheckpointError:
            if not in_memory:
                raise
    values, source, overrides, errors, missing = {}, {}, [], [], []
    for name, default in DEFAULTS.items():
        given = getattr(cfg, name)
        if _unset(cfg, name):
            if name in rec:
                values[name], source[name] = rec[name], how
            else:
                values[name], source[name] = default, "default"
                missing.append(name)
            continue
        values[name], source[name] = given, "given"
        if name in rec and _differs(name, given, rec[name]):
            overrides.append((name, rec[name], given))
            if not allow and name not in CAMERA_FIELDS:
                flag = "--" + name.replace("_", "-")
                errors.append(f"{flag} {given!r} (trained with {rec[name]!r})")
    if errors:
        raise ConditionsMismatch(
            f"checkpoint {cfg.checkpoint} was trained under other conditions than asked: "
            + "; ".join(errors)
            + ". Leave the setting out to use the checkpoint's, or pass --allow-overrides "
            "to evaluate under the given one (the report then lists it as an override)"
        )
    if how == "inferred":
        found = sorted(k for k, s in source.items() if s == "inferred")
        warnings.warn(
            f"checkpoint {cfg.checkpoint} recorded no training conditions (a run from before "
            f"they were recorded): inferred {found} from its saved config, dataset and "
            f"pipeline config; using the current defaults for {missing}",
            stacklevel=2,
        )
    new = dataclasses.replace(cfg, **values)
    return new, Resolved(values, source, tuple(overrides))


def conditions_path(results: str | Path) -> Path:
    """``<results>.conditions.json``: the conditions of every label in a results file."""
    p = Path(results)
    return p.with_name(p.name + ".conditions.json")


def record_conditions(results: str | Path, label: str, resolved: Resolved) -> Path:
    """Record what ``label``'s episodes in ``results`` ran under (atomically; the harness's
    main process is the only writer of a results file and of this one)."""
    from icwm.eval.report import write_text_atomic

    path = conditions_path(results)
    data = json.loads(path.read_text()) if path.is_file() else {}
    values = {k: backend_key(v) if k == "backend" else v for k, v in resolved.values.items()}
    data[label] = {
        "values": values, "source": resolved.source,
        "overrides": [[f, *(backend_key(x) if f == "backend" else x for x in o)]
                      for f, *o in resolved.overrides],
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
