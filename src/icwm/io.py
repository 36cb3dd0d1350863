"""Small file and import helpers every layer may use (standard library only at import time).

- ``atomic_path(path)``: a context manager yielding a temporary name beside ``path`` that
  is renamed onto it when the block succeeds (and removed when it fails), so a reader never
  sees a half-written file. ``write_text_atomic`` / ``write_json_atomic`` /
  ``save_figure`` are built on it.
- ``load_attr("module:attr")``: the object a ``module:attr`` string names, with an error
  that says what is wrong with the string.

The temporary name is ``{prefix}{name}.{pid}.{8 hex}``: unique per writer, and the dataset
store (prefix ``.tmp-``) can tell from the pid whether its writer is still alive.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from icwm.errors import UserError

DEFAULT_TMP_PREFIX = ".tmp."
__all__ = [
    "atomic_path",
    "load_attr",
    "save_figure",
    "temp_beside",
    "write_json_atomic",
    "write_text_atomic",
]


def temp_beside(path: str | Path, prefix: str = DEFAULT_TMP_PREFIX) -> Path:
    """A fresh temporary name in ``path``'s folder: ``{prefix}{name}.{pid}.{8 hex}``."""
    path = Path(path)
    return path.with_name(f"{prefix}{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")


@contextlib.contextmanager
def atomic_path(
    path: str | Path, prefix: str = DEFAULT_TMP_PREFIX, mkdir: bool = True
) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``
    (``os.replace``: atomic on one file system), on an exception delete it. The writer
    must name the format itself where it goes by the suffix (the temp name has none)."""
    path = Path(path)
    if mkdir:
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_beside(path, prefix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(
    path: str | Path, text: str, prefix: str = DEFAULT_TMP_PREFIX, mkdir: bool = True
) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    with atomic_path(path, prefix, mkdir) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json_atomic(
    path: str | Path, obj: Any, prefix: str = DEFAULT_TMP_PREFIX, mkdir: bool = True
) -> Path:
    """``obj`` as JSON (indent 1, sorted keys: stable across runs) at ``path``, atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=1, sort_keys=True), prefix, mkdir)


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Save a matplotlib figure as PNG atomically and close it; returns ``path``."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    plt.close(fig)
    return Path(path)


def load_attr(target: str, what: str = "target", wrap: bool = True) -> Any:
    """The attribute named by ``"module:attr"`` (``attr`` is one name, looked up as is: it
    may contain dots). ``UserError`` naming ``what`` when the string is malformed or
    (``wrap``: a string the user gave) the module or attribute cannot be loaded; with
    ``wrap=False`` (the package's own registries) those errors keep their traceback."""
    module_name, sep, attr = str(target).partition(":")
    if not sep or not module_name or not attr:
        raise UserError(f"{what} must look like 'module:attr', got {target!r}")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as e:
        if not wrap:
            raise
        raise UserError(f"{what} {target!r} cannot be loaded ({type(e).__name__}: {e})") from e
