"""Stage work for the scheduler's tests (icwm.pipeline.schedule): module-level, so a
spawned side process can unpickle it. Each writes ``<dir>/<name>.json`` with its pid and
the time it started and ended, after checking that what it needs was written."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path


def record(dir: str, name: str, needs: tuple[str, ...] = (), wait_for: str = "") -> None:
    """Refuse to start before ``needs`` exist; with ``wait_for``, wait (up to 120 s) until
    that stage has started: a stage that can only finish while another runs beside it."""
    root = Path(dir)
    missing = [n for n in needs if not (root / f"{n}.json").exists()]
    if missing:
        raise RuntimeError(f"{name} started before {missing}")
    start = time.time()
    (root / f"{name}.started").write_text(str(os.getpid()))
    if wait_for:
        deadline = time.time() + 120
        while not (root / f"{wait_for}.started").exists():
            if time.time() > deadline:
                raise TimeoutError(f"{name}: {wait_for} never started beside it")
            time.sleep(0.05)
    (root / f"{name}.json").write_text(
        json.dumps(
            {
                "pid": os.getpid(),
                "start": start,
                "end": time.time(),
                "tqdm_disable": os.environ.get("TQDM_DISABLE"),
            }
        )  # fmt: skip
    )


def fail(dir: str, name: str) -> None:
    if not (Path(dir) / "fixed").exists():
        raise ValueError(f"{name} broke on purpose")
    record(dir, name)


def nothing() -> None:
    """A clear function with nothing to clear."""
