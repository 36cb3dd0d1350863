"""Helpers the tests share (toy models and checkpoints, a served test policy, tiny
training configs, evaluation fixtures): ``from support.policy_toys import tiny_model``.

``tests/`` is on ``sys.path`` through pytest's ``pythonpath`` setting (pyproject.toml), so
no test edits ``sys.path``; a child process a test starts gets it through ``PYTHONPATH``
(``support.child_env()``).
"""

from __future__ import annotations

import os
from pathlib import Path

TESTS_DIR = Path(__file__).resolve().parents[1]


def child_env(**extra: str) -> dict[str, str]:
    """``os.environ`` with ``tests/`` (this package's parent) first on ``PYTHONPATH``."""
    path = os.pathsep.join(p for p in (str(TESTS_DIR), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}
