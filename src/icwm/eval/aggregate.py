"""Group episode records into success rates: per condition x viewpoint, and the seen /
unseen averages of the paper's tables.

A *condition* is what a table row stands for: (suite, model, ablation, strategy). The
averages pool all episodes of a split (sum of successes / sum of trials); with the same
number of episodes per viewpoint, as the harness runs them, that equals the paper's mean
of per-viewpoint rates, and the Wilson interval of the pooled count is the honest one.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

from icwm.eval.results import EpisodeRecord, azimuth_split
from icwm.eval.stats import Difference, Rate, clustered_difference, rate

ABLATION_LABELS = {
    "none": "full",
    "no_actions": "w/o act.",
    "no_images": "w/o img.",
    "no_context": "w/o ctx.",
    "false_context": "false ctx.",
}
STRATEGY_LABELS = {"random": "Random", "xy": "XY-only", "z": "Z-only", "r": "R-only"}
SPLITS = ("seen", "unseen", "other")


def factor_order(factor: str, value: str) -> tuple[int, str]:
    """The paper's column order: full context first, then the ablations; Random first."""
    known = list(ABLATION_LABELS if factor == "ablation" else STRATEGY_LABELS)
    return (known.index(value) if value in known else len(known), value)


@dataclasses.dataclass(frozen=True)
class Condition:
    suite: str
    model: str
    ablation: str = "none"
    strategy: str = "random"

    @property
    def label(self) -> str:
        """Row label: the model, plus what differs from the default protocol."""
        parts = [self.model]
        if self.ablation != "none":
            parts.append(ABLATION_LABELS.get(self.ablation, self.ablation))
        if self.strategy != "random":
            parts.append(STRATEGY_LABELS.get(self.strategy, self.strategy))
        return " / ".join(parts)

    @property
    def is_default_protocol(self) -> bool:
        return self.ablation == "none" and self.strategy == "random"

    def sort_key(self) -> tuple:
        return (
            self.suite,
            self.model,
            factor_order("ablation", self.ablation),
            factor_order("strategy", self.strategy),
        )


@dataclasses.dataclass
class Cell:
    """Counts behind one table cell."""

    successes: int = 0
    trials: int = 0
    decode_failures: int = 0
    steps: int = 0
    errors: int = 0
    wall_s: float = 0.0

    def add(self, r: EpisodeRecord) -> None:
        self.successes += int(bool(r.success))
        self.trials += 1
        self.decode_failures += int(r.decode_failures)
        self.steps += int(r.steps)
        self.errors += int(r.error is not None)
        self.wall_s += float(r.wall_s)

    @property
    def rate(self) -> Rate:
        return rate(self.successes, self.trials)


@dataclasses.dataclass
class Summary:
    """All cells: per (condition, azimuth) and per (condition, split)."""

    by_view: dict[tuple[Condition, float], Cell]
    by_split: dict[tuple[Condition, str], Cell]

    @property
    def conditions(self) -> list[Condition]:
        return sorted({c for c, _ in self.by_view}, key=Condition.sort_key)

    def main_conditions(self, suite: str) -> list[Condition]:
        """The models under the default protocol (what the polar and split figures show);
        all conditions when a suite was only run with ablations or other strategies."""
        conds = [c for c in self.conditions if c.suite == suite]
        return [c for c in conds if c.is_default_protocol] or conds

    def suites(self) -> list[str]:
        return sorted({c.suite for c in self.conditions})

    def azimuths(self, suite: str | None = None) -> list[float]:
        return sorted({az for c, az in self.by_view if suite is None or c.suite == suite})

    def view(self, cond: Condition, azimuth: float) -> Cell:
        return self.by_view.get((cond, azimuth), Cell())

    def split(self, cond: Condition, split: str) -> Cell:
        return self.by_split.get((cond, split), Cell())


def condition_of(r: EpisodeRecord) -> Condition:
    return Condition(r.suite, r.model, r.ablation, r.strategy)


def summarize(records: Iterable[EpisodeRecord]) -> Summary:
    by_view: dict[tuple[Condition, float], Cell] = defaultdict(Cell)
    by_split: dict[tuple[Condition, str], Cell] = defaultdict(Cell)
    for r in records:
        cond = condition_of(r)
        az = round(float(r.azimuth_deg) % 360.0, 6)
        by_view[(cond, az)].add(r)
        by_split[(cond, azimuth_split(az))].add(r)
    return Summary(dict(by_view), dict(by_split))


def _run_name(record: EpisodeRecord) -> str:
    """A training run: its checkpoint folder's name (``icwm_s0``), so one run's episodes
    split over several results files (or folders holding the same weights) stay one run."""
    return Path(record.checkpoint).name if record.checkpoint else record.model


def paired_difference(
    a: Sequence[EpisodeRecord], b: Sequence[EpisodeRecord], split: str
) -> Difference | None:
    """The success of episodes ``a`` minus that of ``b`` on ``split`` (main evaluation, no
    ablation), paired by scene (task, camera, initial state), with the bootstrap over
    scenes and training runs of ``clustered_difference``; None if either has no episode."""

    def runs(records: Sequence[EpisodeRecord]) -> list[list]:
        by_run: dict[str, list] = {}
        for r in records:
            if r.ablation == "none" and r.split == split:
                cell = ((r.task, r.psi_key, r.episode), bool(r.success))
                by_run.setdefault(_run_name(r), []).append(cell)
        return list(by_run.values())

    runs_a, runs_b = runs(a), runs(b)
    return clustered_difference(runs_a, runs_b) if runs_a and runs_b else None
