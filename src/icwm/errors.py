"""One exception type for bad input, and the checks the configs share.

``UserError`` marks an error caused by what the user gave (a config value, a path, a
dataset, a checkpoint, a port): ``icwm`` prints its message on one line and exits 2,
where any other exception is a bug and keeps its traceback. It is a ``ValueError``, so
code that catches ``ValueError`` (and tyro, for a config's ``__post_init__``) still works;
``icwm.data.store.DatasetError`` and ``icwm.train.checkpoint.CheckpointError`` subclass it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


class UserError(ValueError):
    """Bad input; the message names the value, where it came from and what is valid."""


def check_min(owner: str, name: str, value: float, lo: float) -> None:
    if not value >= lo:
        raise UserError(f"{owner}.{name} must be >= {lo:g}, got {value!r}")


def check_range(owner: str, name: str, value: float, lo: float, hi: float) -> None:
    """``lo <= value <= hi``."""
    if not lo <= value <= hi:
        raise UserError(f"{owner}.{name} must be in [{lo:g}, {hi:g}], got {value!r}")


def check_choice(owner: str, name: str, value: Any, choices: Iterable[Any]) -> None:
    choices = list(choices)
    if value not in choices:
        valid = ", ".join(str(c) if c != "" else "''" for c in choices)
        raise UserError(f"{owner}.{name}={value!r} is not valid; valid: {valid}")


def check_fields(
    cfg: Any, choices: Mapping[str, Iterable[Any]], positive: Iterable[str] = ()
) -> None:
    """``check_choice`` on each field of ``cfg`` named in ``choices`` (name: its valid
    values), then ``check_min(..., 1)`` on each one in ``positive``; the messages name the
    config's class (``ModelConfig.variant='bc' is not valid; valid: mv, ...``)."""
    owner = type(cfg).__name__
    for name, valid in choices.items():
        check_choice(owner, name, getattr(cfg, name), valid)
    for name in positive:
        check_min(owner, name, getattr(cfg, name), 1)


class MissingPathError(UserError, FileNotFoundError):
    """A file or directory the user named does not exist (or lacks what it should hold)."""


class PathExistsError(UserError, FileExistsError):
    """An output the user named already exists and would be overwritten."""
