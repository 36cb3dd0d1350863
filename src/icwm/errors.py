"""One exception type for bad input, and the checks the configs share.

``UserError`` marks an error caused by what the user gave (a config value, a path, a
dataset, a checkpoint, a port): ``icwm`` prints its message on one line and exits 2,
where any other exception is a bug and keeps its traceback. It is a ``ValueError``, so
code that catches ``ValueError`` (and tyro, for a config's ``__post_init__``) still works;
``icwm.data.store.DatasetError`` and ``icwm.train.checkpoint.CheckpointError`` subclass it.
"""

from __future__ import annotations

from collections.abc import Iterable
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


class MissingPathError(UserError, FileNotFoundError):
    """A file or directory the user named does not exist (or lacks what it should hold)."""


class PathExistsError(UserError, FileExistsError):
    """An output the user named already exists and would be overwritten."""
