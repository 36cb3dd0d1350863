"""Success-rate statistics: Wilson score intervals, and a bootstrap for a difference.

The Wilson interval is used instead of the normal approximation because evaluation
success rates sit near 0 and 1 (held-out viewpoints, collapsed ablations), where the
normal interval leaves [0, 1] and has a zero width at k = 0 or k = n.

It treats every episode as independent. Pooled over training seeds they are not: every
seed and every model meets the same scenes (episode i of a view is the task's fixed
initial state i), and some scenes fail for all of them. ``clustered_difference`` gives
the interval of one model's rate minus another's that resamples those scenes (shared by
both models, so the comparison stays paired) and the training runs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Hashable, Sequence

import numpy as np

Z_95 = 1.959963984540054  # two-sided 95% standard-normal quantile


@dataclasses.dataclass(frozen=True)
class Rate:
    """``successes`` out of ``trials`` with its Wilson interval (fractions in [0, 1])."""

    successes: int
    trials: int
    low: float
    high: float

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    def pct(self, digits: int = 1) -> str:
        """``"50.0"``, or ``"-"`` when nothing was evaluated."""
        return f"{100 * self.rate:.{digits}f}" if self.trials else "-"

    def pct_ci(self, digits: int = 1) -> str:
        """``"50.0 [23.7, 76.3]"`` (percent)."""
        if not self.trials:
            return "-"
        return f"{self.pct(digits)} [{100 * self.low:.{digits}f}, {100 * self.high:.{digits}f}]"


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion: (low, high) in [0, 1].

    centre = (p + z^2 / 2n) / (1 + z^2 / n)
    half   = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2)
    """
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return (0.0, 1.0)  # no information: the whole range
    n, p, z2 = trials, successes / trials, z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # At k = 0 the low end is exactly 0 and at k = n the high end exactly 1; set them so
    # round-off does not print 0.9999... for a perfect score.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return (low, high)


def rate(successes: int, trials: int) -> Rate:
    low, high = wilson_interval(successes, trials)
    return Rate(successes, trials, low, high)


@dataclasses.dataclass(frozen=True)
class Difference:
    """Rate of A minus rate of B (fractions) with a 95 % bootstrap interval."""

    diff: float
    low: float
    high: float
    cells: int  # scenes (cluster keys) both models were evaluated on
    runs: tuple[int, int]  # training runs of A and of B

    def pct_ci(self, digits: int = 1) -> str:
        """``"+14.7 [+6.1, +23.0]"`` (percentage points)."""
        d, lo, hi = (f"{100 * x:+.{digits}f}" for x in (self.diff, self.low, self.high))
        return f"{d} [{lo}, {hi}]"


Run = Sequence[tuple[Hashable, bool]]  # one training run's episodes: (scene key, success)


def _cell_counts(runs: Sequence[Run], cells: list) -> tuple[np.ndarray, np.ndarray]:
    """successes and trials [runs, cells]."""
    index = {c: j for j, c in enumerate(cells)}
    wins, trials = np.zeros((len(runs), len(cells))), np.zeros((len(runs), len(cells)))
    for i, run in enumerate(runs):
        for cell, ok in run:
            if cell in index:
                trials[i, index[cell]] += 1
                wins[i, index[cell]] += bool(ok)
    return wins, trials


def clustered_difference(
    a: Sequence[Run], b: Sequence[Run], n_boot: int = 4000, seed: int = 0
) -> Difference:
    """Pooled success of ``a`` minus that of ``b``, each a list of training runs.

    Each bootstrap draw resamples the scenes both models share (one draw for both: the
    comparison is paired by scene) and, separately for each model, its training runs;
    the pooled rates are recomputed on the drawn cells. The interval is the 2.5 / 97.5
    percentiles of the drawn differences. Only scenes both models met count, so the point
    estimate can differ from the two pooled rates when their scenes differ.
    """
    if not a or not b:
        raise ValueError(f"need at least one run of each model, got {len(a)} and {len(b)}")
    shared = {c for run in a for c, _ in run} & {c for run in b for c, _ in run}
    cells = sorted(shared, key=repr)
    if not cells:
        raise ValueError("the two models share no scene (cluster key): nothing to compare")
    wa, na = _cell_counts(a, cells)
    wb, nb = _cell_counts(b, cells)
    diff = wa.sum() / na.sum() - wb.sum() / nb.sum()
    rng = np.random.default_rng(seed)

    def weights(n: int) -> np.ndarray:  # [n_boot, n]: how often each item was drawn
        return rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot).astype(float)

    w_cell = weights(len(cells))
    w_a, w_b = weights(len(a)), weights(len(b))

    def rates(w_run: np.ndarray, wins: np.ndarray, trials: np.ndarray) -> np.ndarray:
        num = np.einsum("br,rc,bc->b", w_run, wins, w_cell)
        den = np.einsum("br,rc,bc->b", w_run, trials, w_cell)
        return num / np.maximum(den, 1e-12)

    draws = rates(w_a, wa, na) - rates(w_b, wb, nb)
    low, high = np.percentile(draws, [2.5, 97.5])
    return Difference(float(diff), float(low), float(high), len(cells), (len(a), len(b)))
