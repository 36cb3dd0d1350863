"""Cached, resumable, timed stages.

A stage is a name, the hash of everything its result depends on (its own settings and
the hashes of the stages it reads), a function that does the work and a function that
clears its outputs. Its state lives in ``<out>/stages/<name>.json``:

- ``running`` with the hash, written before the work starts: an interrupted run finds it,
  and with the same hash the work simply resumes (the data, train and eval layers resume
  internally); with another hash the partial outputs are cleared first;
- ``done`` with the hash, wall and CPU seconds and the load average, written atomically
  after the work finished: a rerun with the same hash skips the stage.

Upstream hashes are folded into downstream ones, so a changed setting reruns its stage
and every stage after it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from icwm.io import write_json_atomic


def config_hash(*parts: Any) -> str:
    """A short stable hash of JSON-able values and dataclasses."""

    def plain(x: Any) -> Any:
        return dataclasses.asdict(x) if dataclasses.is_dataclass(x) else x

    text = json.dumps([plain(p) for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cpu_seconds() -> float:
    """User + system CPU of this process and its finished children (worker pools)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@dataclasses.dataclass(frozen=True)
class StageTiming:
    """What one stage cost; ``skipped`` means a finished result was reused."""

    name: str
    wall_s: float
    cpu_s: float
    load_avg: float  # 1-min load average when it finished (how shared the machine was)
    skipped: bool


class StageRunner:
    """Runs stages in order under ``<out>/stages``, recording their timings."""

    def __init__(self, out: Path, force: bool = False, log: Callable[[str], None] = print):
        self.dir = Path(out) / "stages"
        self.force, self.log = force, log
        self.timings: list[StageTiming] = []

    def marker(self, name: str) -> Path:
        return self.dir / f"{name}.json"

    def state(self, name: str) -> dict[str, Any] | None:
        path = self.marker(name)
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):  # missing, or unreadable: treat as never run
            return None

    def is_done(self, name: str, digest: str) -> bool:
        state = self.state(name)
        return bool(state and state.get("status") == "done" and state.get("hash") == digest)

    def finished(self, name: str, digest: str, legacy_digest: str | None = None) -> bool:
        """Would ``run`` skip this stage (done with its hash, or its legacy hash)?"""
        if self.force:
            return False
        legacy = bool(legacy_digest) and self.is_done(name, legacy_digest)
        return self.is_done(name, digest) or legacy

    def run(
        self,
        name: str,
        digest: str,
        work: Callable[[], Any],
        clear: Callable[[], None] | None = None,
        cache: bool = True,
        legacy_digest: str | None = None,
    ) -> StageTiming:
        """Run ``work`` unless stage ``name`` is done with hash ``digest`` (``cache=False``:
        run it anyway, for cheap stages that must always happen, like the report). Done
        with ``legacy_digest`` (the same settings under an older hash scheme) counts as
        done too, and the marker takes the new hash."""
        state = self.state(name)
        if cache and not self.force and legacy_digest and self.is_done(name, legacy_digest):
            write_json_atomic(self.marker(name), {**state, "hash": digest})
            self.log(f"[{name}] done earlier (its hash from before {digest}), kept")
            state = self.state(name)
        if cache and not self.force and self.is_done(name, digest):
            timing = StageTiming(name, state["wall_s"], state["cpu_s"], state["load_avg"], True)
            self.log(
                f"[{name}] done earlier ({state['wall_s']:.0f} s then), skipped: "
                f"hash {digest} unchanged"
            )
            self.timings.append(timing)
            return timing
        if state is not None and (self.force or state.get("hash") != digest):
            why = "--force" if self.force else f"settings changed ({state.get('hash')} -> {digest})"
            self.log(f"[{name}] {why}: clearing its old outputs")
            if clear is not None:
                clear()
        elif state is not None and state.get("status") != "done":
            self.log(f"[{name}] interrupted earlier: resuming")
        write_json_atomic(self.marker(name), {"status": "running", "hash": digest})
        self.log(f"[{name}] start (load average {os.getloadavg()[0]:.1f})")
        t0, c0 = time.perf_counter(), cpu_seconds()
        work()
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        load = os.getloadavg()[0]
        write_json_atomic(
            self.marker(name),
            {
                "status": "done",
                "hash": digest,
                "wall_s": round(wall, 2),
                "cpu_s": round(cpu, 2),
                "load_avg": round(load, 2),
                "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
            },
        )
        self.log(f"[{name}] finished in {wall:.1f} s (CPU {cpu:.1f} s, load {load:.1f})")
        timing = StageTiming(name, wall, cpu, load, False)
        self.timings.append(timing)
        return timing


def timing_table(timings: list[StageTiming]) -> str:
    """Markdown table of the stages' wall and CPU time, with the total."""
    lines = [
        "| stage | wall s | CPU s | load avg | this run |",
        "|---|---|---|---|---|",
    ]
    for t in timings:
        reused = "reused" if t.skipped else "ran"
        lines.append(f"| {t.name} | {t.wall_s:.1f} | {t.cpu_s:.1f} | {t.load_avg:.1f} | {reused} |")
    wall, cpu = sum(t.wall_s for t in timings), sum(t.cpu_s for t in timings)
    lines.append(f"| **total** | {wall:.1f} | {cpu:.1f} | | |")
    return "\n".join(lines)
