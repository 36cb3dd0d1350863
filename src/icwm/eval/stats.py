"""Success-rate statistics: Wilson score intervals.

The Wilson interval is used instead of the normal approximation because evaluation
success rates sit near 0 and 1 (held-out viewpoints, collapsed ablations), where the
normal interval leaves [0, 1] and has a zero width at k = 0 or k = n.
"""

from __future__ import annotations

import dataclasses
import math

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
