"""Named presets of every command in one registry, and renamed names kept for a release.

A command's module declares its presets with ``register(command, presets)``; the CLI
looks them up with ``icwm <command> --preset NAME``. A name means one config in the whole
project: registering a name twice, for the same command or for two, is an error naming
the duplicate (``paper`` used to be both a train and an eval preset). A renamed preset or
flag keeps its old name for one release: using it prints a deprecation message
(``deprecated``) and then works as the new one.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

C = TypeVar("C")

# preset name -> the command it belongs to (every registered preset of the project)
_OWNERS: dict[str, str] = {}
# (command, old preset name) -> new name
_RENAMED: dict[tuple[str, str], str] = {}


class DuplicatePresetError(ValueError):
    """A preset name registered twice."""


def deprecated(old: str, new: str, where: str = "icwm") -> None:
    """Tell the user ``old`` was renamed ``new`` (it still works for this release)."""
    print(
        f"{where}: {old} is deprecated and will be removed in the next release; use {new}",
        file=sys.stderr,
    )


def register(
    command: str,
    presets: Mapping[str, C] | Iterable[tuple[str, C]],
    renamed: Mapping[str, str] | None = None,
) -> dict[str, C]:
    """Add ``command``'s presets to the registry; returns them as a dict.

    ``presets``: a mapping or (name, config) pairs (pairs catch a name given twice in
    one list, which a dict literal would silently overwrite). ``renamed``: old name ->
    new name, accepted by ``resolve`` with a deprecation message."""
    pairs = list(presets.items() if isinstance(presets, Mapping) else presets)
    out: dict[str, C] = {}
    for name, cfg in pairs:
        if name in out:
            raise DuplicatePresetError(f"preset {name!r} is given twice for {command!r}")
        owner = _OWNERS.get(name)
        if owner is not None and owner != command:
            raise DuplicatePresetError(
                f"preset {name!r} of {command!r} is already a preset of {owner!r}: "
                "every preset name must be unique across commands"
            )
        out[name] = cfg
    for name in out:
        _OWNERS[name] = command
    for old, new in (renamed or {}).items():
        if new not in out:
            raise ValueError(f"renamed preset {old!r} -> {new!r}: {command!r} has no {new!r}")
        _RENAMED[(command, old)] = new
    return out


def owners() -> dict[str, str]:
    """Every registered preset name -> its command (of the modules imported so far)."""
    return dict(_OWNERS)


def resolve(command: str, name: str, presets: Mapping[str, Any]) -> str:
    """The current name of preset ``name`` of ``command`` (a renamed one is announced)."""
    if name not in presets and (command, name) in _RENAMED:
        new = _RENAMED[(command, name)]
        deprecated(f"preset {name!r}", f"--preset {new}", f"icwm {command}")
        return new
    return name


def rename_flags(args: list[str], renamed: Mapping[str, str], where: str) -> list[str]:
    """``args`` with every old flag of ``renamed`` (``--old``: ``--new``) replaced by its
    new name, each announced once. ``--a-b`` and ``--a_b`` are the same flag."""
    norm = {old.replace("_", "-"): new for old, new in renamed.items()}
    out = []
    for arg in args:
        flag, eq, value = arg.partition("=")
        new = norm.get(flag.replace("_", "-")) if flag.startswith("--") else None
        if new is None:
            out.append(arg)
            continue
        deprecated(flag, new, where)
        out.append(f"{new}{eq}{value}")
    return out
