"""PNG figures of a Summary (matplotlib, Agg backend: no display needed).

- ``polar_success``: success per viewpoint around the circle, one line per model; seen
  viewpoints filled, unseen hollow, so the held-out gaps are visible at a glance.
- ``split_bars``: seen / unseen averages per model with Wilson 95% error bars.
- ``factor_bars``: the ablation (or probing-strategy) comparison for one model.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: headless machines and worker processes
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from icwm.eval.aggregate import ABLATION_LABELS, STRATEGY_LABELS, Condition, Summary  # noqa: E402
from icwm.eval.results import azimuth_split  # noqa: E402
from icwm.io import save_figure  # noqa: E402


def _errbars(cells) -> tuple[np.ndarray, np.ndarray]:
    rates = np.array([c.rate.rate if c.trials else np.nan for c in cells]) * 100
    lows = np.array([c.rate.low if c.trials else np.nan for c in cells]) * 100
    highs = np.array([c.rate.high if c.trials else np.nan for c in cells]) * 100
    return rates, np.vstack([rates - lows, highs - rates])


def polar_success(summary: Summary, suite: str, path: Path) -> Path:
    conds = summary.main_conditions(suite)
    azimuths = summary.azimuths(suite)
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="polar")
    for i, cond in enumerate(conds):
        color = f"C{i % 10}"
        theta = np.radians(azimuths + azimuths[:1])
        rates = [100 * summary.view(cond, a).rate.rate for a in azimuths]
        ax.plot(theta, rates + rates[:1], color=color, lw=1.5, label=cond.label)
        for a, r in zip(azimuths, rates, strict=True):
            seen = azimuth_split(a) == "seen"
            ax.plot(
                math.radians(a), r, "o", ms=6, color=color,
                markerfacecolor=color if seen else "white", markeredgewidth=1.5,
            )  # fmt: skip
    ax.set_ylim(0, 100)
    ax.set_rticks([25, 50, 75, 100])
    ax.set_rlabel_position(-90 / 2 + 90 / 4)  # between grid lines, away from 0/90 deg
    ax.set_thetagrids(azimuths, [f"{a:g}°" for a in azimuths])
    ax.set_title(f"{suite}: success % per camera azimuth\n(filled: seen, hollow: unseen)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.05, 1.0), fontsize=8)
    return save_figure(fig, path)


def split_bars(summary: Summary, suite: str, path: Path) -> Path:
    conds = summary.main_conditions(suite)
    splits = [s for s in ("seen", "unseen") if any(summary.split(c, s).trials for c in conds)]
    fig, ax = plt.subplots(figsize=(max(4, 1.3 * len(conds) + 2), 4))
    width = 0.8 / max(1, len(splits))
    x = np.arange(len(conds))
    for j, split in enumerate(splits):
        rates, err = _errbars([summary.split(c, split) for c in conds])
        ax.bar(x + (j - (len(splits) - 1) / 2) * width, rates, width, yerr=err, capsize=4,
               label=split, color=["C0", "C1"][j])  # fmt: skip
    ax.set_xticks(x, [c.label for c in conds], rotation=20, ha="right")
    ax.set_ylim(0, 100)
    ax.set_ylabel("success % (95% Wilson CI)")
    ax.set_title(f"{suite}: seen vs unseen viewpoints")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def factor_bars(
    summary: Summary, conds: list[Condition], factor: str, split: str, path: Path
) -> Path:
    labels = ABLATION_LABELS if factor == "ablation" else STRATEGY_LABELS
    names = [labels.get(getattr(c, factor), getattr(c, factor)) for c in conds]
    rates, err = _errbars([summary.split(c, split) for c in conds])
    fig, ax = plt.subplots(figsize=(max(4, 1.1 * len(conds) + 2), 4))
    ax.bar(names, rates, yerr=err, capsize=4, color=[f"C{i}" for i in range(len(conds))])
    for i, (r, up) in enumerate(zip(rates, err[1], strict=True)):
        if not np.isnan(r):  # label above the error bar, not on it
            ax.text(i, r + up + 1.5, f"{r:.1f}", ha="center", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel(f"success % on {split} viewpoints (95% CI)")
    c0 = conds[0]
    what = "context ablation" if factor == "ablation" else "probing strategy"
    ax.set_title(f"{c0.suite}: {c0.model}, {what}")
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)
