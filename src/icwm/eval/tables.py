"""Markdown and CSV tables in the paper's layout.

- Main table, one per suite: rows are models (conditions), columns the viewpoints, then
  the seen and unseen averages with 95% Wilson intervals.
- Comparison tables (the paper's ablation and probing-strategy tables): for one model,
  rows are the unseen viewpoints plus their average, columns the values of one factor
  (context ablation or probing strategy), each with its relative change to the first.
"""

from __future__ import annotations

import csv
import io

from icwm.eval.aggregate import (
    ABLATION_LABELS,
    STRATEGY_LABELS,
    Cell,
    Condition,
    Summary,
    factor_order,
)
from icwm.eval.results import azimuth_split

SPLIT_TITLES = {"seen": "Seen avg", "unseen": "Unseen avg", "other": "Other avg"}


def _deg(az: float) -> str:
    return f"{az:g}°"


def _view_cell(cell: Cell) -> str:
    r = cell.rate
    if not r.trials:
        return "-"
    return f"{r.pct()} [{100 * r.low:.0f}, {100 * r.high:.0f}]"


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _splits_present(summary: Summary, suite: str) -> list[str]:
    present = {azimuth_split(az) for az in summary.azimuths(suite)}
    return [s for s in ("seen", "unseen", "other") if s in present]


def main_table(summary: Summary, suite: str) -> str:
    """Rows: conditions of ``suite``; columns: viewpoints (seen first), split averages."""
    order = {"seen": 0, "unseen": 1, "other": 2}
    azimuths = sorted(summary.azimuths(suite), key=lambda a: (order[azimuth_split(a)], a))
    splits = _splits_present(summary, suite)
    header = ["model"] + [_deg(a) + ("" if azimuth_split(a) == "seen" else "*") for a in azimuths]
    header += [SPLIT_TITLES[s] for s in splits]
    rows = []
    for cond in (c for c in summary.conditions if c.suite == suite):
        row = [cond.label] + [_view_cell(summary.view(cond, a)) for a in azimuths]
        row += [summary.split(cond, s).rate.pct_ci() for s in splits]
        rows.append(row)
    return _md(header, rows)


def factor_groups(summary: Summary, factor: str) -> dict[tuple, list[Condition]]:
    """Conditions that differ only in ``factor`` ('ablation' | 'strategy'), grouped, each
    group in the paper's column order (full / Random first)."""
    groups: dict[tuple, list[Condition]] = {}
    for c in summary.conditions:
        if factor == "ablation":
            groups.setdefault((c.suite, c.model, c.strategy), []).append(c)
        else:
            groups.setdefault((c.suite, c.model, c.ablation), []).append(c)
    return {
        k: sorted(v, key=lambda c: factor_order(factor, getattr(c, factor)))
        for k, v in groups.items()
        if len(v) > 1
    }


def comparison_split(summary: Summary, conds: list[Condition]) -> str:
    """The paper compares on unseen viewpoints; fall back to seen if none were run."""
    return "unseen" if any(summary.split(c, "unseen").trials for c in conds) else "seen"


def _relative_cell(current: Cell, reference: Cell | None) -> str:
    """``"21.6 (-13.6%)"``: the rate and its relative change to the reference column."""
    text = current.rate.pct()
    if reference is None or not current.trials or not reference.trials:
        return text
    if reference.rate.rate == 0:
        return text
    return f"{text} ({100 * (current.rate.rate / reference.rate.rate - 1):+.1f}%)"


def comparison_tables(summary: Summary, factor: str) -> list[tuple[str, str]]:
    """[(title, markdown)] for every model evaluated under more than one ``factor``."""
    labels = ABLATION_LABELS if factor == "ablation" else STRATEGY_LABELS
    out = []
    for (suite, model, held), conds in sorted(factor_groups(summary, factor).items()):
        split = comparison_split(summary, conds)
        azimuths = [a for a in summary.azimuths(suite) if azimuth_split(a) == split]
        base = conds[0]
        header = ["viewpoint"] + [labels.get(getattr(c, factor), getattr(c, factor)) for c in conds]
        rows = []
        for a in azimuths:
            ref = summary.view(base, a)
            rows.append(
                [_deg(a)]
                + [_relative_cell(summary.view(c, a), None if c == base else ref) for c in conds]
            )
        ref = summary.split(base, split)
        rows.append(
            ["avg"]
            + [_relative_cell(summary.split(c, split), None if c == base else ref) for c in conds]
        )
        rows.append(["95% CI (avg)"] + [_ci(summary.split(c, split)) for c in conds])
        what = "context ablation" if factor == "ablation" else "probing strategy"
        fixed = f", {held}" if held not in ("none", "random") else ""
        out.append((f"{suite}: {model}{fixed}, {what} ({split} viewpoints)", _md(header, rows)))
    return out


def _ci(cell: Cell) -> str:
    r = cell.rate
    return f"[{100 * r.low:.1f}, {100 * r.high:.1f}]" if r.trials else "-"


CSV_FIELDS = [
    "suite", "model", "ablation", "strategy", "label", "viewpoint", "split", "successes",
    "trials", "rate", "ci_low", "ci_high", "decode_failures", "mean_steps", "errors",
    "wall_s",
]  # fmt: skip


def csv_table(summary: Summary) -> str:
    """Long format: one row per condition x viewpoint, then per condition x split average."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    writer.writeheader()

    def row(cond: Condition, viewpoint: str, split: str, cell: Cell) -> dict:
        r = cell.rate
        return {
            "suite": cond.suite, "model": cond.model, "ablation": cond.ablation,
            "strategy": cond.strategy, "label": cond.label, "viewpoint": viewpoint,
            "split": split, "successes": r.successes, "trials": r.trials,
            "rate": f"{r.rate:.6f}", "ci_low": f"{r.low:.6f}", "ci_high": f"{r.high:.6f}",
            "decode_failures": cell.decode_failures,
            "mean_steps": f"{cell.steps / cell.trials:.2f}" if cell.trials else "",
            "errors": cell.errors, "wall_s": f"{cell.wall_s:.2f}",
        }  # fmt: skip

    for cond in summary.conditions:
        for az in summary.azimuths(cond.suite):
            cell = summary.view(cond, az)
            if cell.trials:
                writer.writerow(row(cond, f"{az:g}", azimuth_split(az), cell))
        for split in ("seen", "unseen", "other"):
            cell = summary.split(cond, split)
            if cell.trials:
                writer.writerow(row(cond, f"{split}_avg", split, cell))
    return buf.getvalue()
