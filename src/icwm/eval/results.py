"""Per-episode evaluation results as JSON lines: append-only, crash-tolerant, resumable.

One line per finished episode. The file is the source of truth for resuming: an
evaluation reads the keys already present and only runs the rest. A crash while writing
can leave a half-written last line; ``ResultStore`` drops it (truncating the file back to
the last complete line) before appending, so every episode is counted exactly once.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from icwm.envs.psi import HELDOUT_AZIMUTHS, TRAIN_AZIMUTHS
from icwm.errors import MissingPathError, UserError

SCHEMA_VERSION = 1


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """The outcome of one evaluation episode (one JSON line)."""

    model: str  # label of the evaluated policy (rows of the tables), e.g. "icwm", "mv"
    suite: str  # task suite spec the task was drawn from
    task: str
    azimuth_deg: float
    psi_key: str
    psi: dict[str, Any]
    episode: int  # index into the task's fixed initial states
    seed: int
    success: bool
    steps: int  # env steps executed (not counting wait steps)
    decode_failures: int = 0  # FAST chunks that decoded to the wrong length
    ablation: str = "none"
    strategy: str = "random"
    n_context: int = 0
    variant: str = ""  # model variant from the checkpoint ("mv" | "exp" | "icwm" | "expert")
    checkpoint: str = ""
    wall_s: float = 0.0
    error: str | None = None  # traceback summary when the episode crashed (success False)
    schema: int = SCHEMA_VERSION

    @property
    def key(self) -> tuple:
        """What identifies an episode across runs: resume skips keys already recorded."""
        return episode_key(
            self.model, self.ablation, self.strategy, self.task, self.psi_key, self.episode
        )

    @property
    def split(self) -> str:
        """'seen' / 'unseen' / 'other' by the paper's azimuth protocol."""
        return azimuth_split(self.azimuth_deg)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeRecord:
        names = {f.name for f in dataclasses.fields(cls)}
        missing = {"model", "task", "azimuth_deg", "psi_key", "episode", "success"} - set(d)
        if missing:
            raise ValueError(f"result line lacks {sorted(missing)}: {d!r}")
        # Unknown keys (written by a newer version) are ignored rather than fatal.
        return cls(**{k: v for k, v in d.items() if k in names})


def episode_key(
    model: str, ablation: str, strategy: str, task: str, psi_key: str, episode: int
) -> tuple:
    return (model, ablation, strategy, task, psi_key, int(episode))


def azimuth_split(azimuth_deg: float) -> str:
    az = round(float(azimuth_deg) % 360.0, 6)
    if az in TRAIN_AZIMUTHS:
        return "seen"
    if az in HELDOUT_AZIMUTHS:
        return "unseen"
    return "other"


def _complete_prefix_length(data: bytes) -> int:
    """Length of the longest prefix made of complete, parseable lines."""
    good = 0
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break  # no newline: the last line was cut off mid-write
        line = data[pos:nl].strip()
        if line:
            try:
                json.loads(line)
            except json.JSONDecodeError:
                break  # a torn line (crash mid-write, then more appended is impossible)
        pos = nl + 1
        good = pos
    return good


class ResultStore:
    """Append-only JSONL file of EpisodeRecords for one evaluation (or several)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def repair(self) -> int:
        """Drop a truncated tail (half-written last line). Returns the bytes removed."""
        if not self.path.exists():
            return 0
        data = self.path.read_bytes()
        keep = _complete_prefix_length(data)
        if keep == len(data):
            return 0
        with open(self.path, "r+b") as f:
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
        return len(data) - keep

    def records(self) -> list[EpisodeRecord]:
        """What is recorded so far ([] before the first episode)."""
        return list(iter_records([self.path])) if self.path.exists() else []

    def done_keys(self) -> set[tuple]:
        return {r.key for r in self.records()}

    def append(self, record: EpisodeRecord) -> None:
        """Write one line and fsync it, so a finished episode survives a crash."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(record.to_json() + "\n")
            f.flush()
            os.fsync(f.fileno())


def iter_records(paths: Iterable[str | os.PathLike]) -> Iterator[EpisodeRecord]:
    """Records from several files; a torn last line is skipped, duplicates (same key and
    checkpoint, e.g. the same file listed twice) are yielded once, the first one winning."""
    seen: set[tuple] = set()
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise MissingPathError(f"results file not found: {path}")
        data = path.read_bytes()
        for lineno, line in enumerate(data[: _complete_prefix_length(data)].splitlines(), 1):
            if not line.strip():
                continue
            try:
                record = EpisodeRecord.from_dict(json.loads(line))
            except (ValueError, TypeError) as e:
                raise UserError(f"{path}:{lineno}: bad result line ({e})") from e
            # The checkpoint too: runs of one model with several training seeds share
            # every other field and are pooled, not collapsed.
            if (record.key, record.checkpoint) not in seen:
                seen.add((record.key, record.checkpoint))
                yield record
