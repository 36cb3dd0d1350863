"""Build the evaluation report: tables (Markdown + CSV) and figures from result files.

Extension hook for later analyses: any ``analysis_*.md`` file found in the report's
output directory or next to a results file is appended as its own section (sorted by
name), and Python code can ``register_section(fn)`` with ``fn(summary, out_dir) ->
markdown | None`` to add computed sections. Rollout GIFs recorded by ``icwm eval``
(``gifs/`` next to a results file) are listed at the end.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path

from icwm.errors import UserError
from icwm.eval import figures, tables
from icwm.eval.aggregate import Summary, paired_difference, summarize
from icwm.eval.results import EpisodeRecord, iter_records
from icwm.io import write_text_atomic

SectionHook = Callable[[Summary, Path], "str | None"]
_SECTION_HOOKS: list[SectionHook] = []


def register_section(fn: SectionHook) -> SectionHook:
    """Add a computed section to every report (usable as a decorator)."""
    if fn not in _SECTION_HOOKS:
        _SECTION_HOOKS.append(fn)
    return fn


def _analysis_files(out_dir: Path, result_paths: Sequence[Path]) -> list[Path]:
    dirs = {out_dir.resolve()} | {p.resolve().parent for p in result_paths}
    found = {f.resolve() for d in dirs if d.is_dir() for f in d.glob("analysis_*.md")}
    return sorted(found, key=lambda f: (f.name, str(f)))


def _gifs(out_dir: Path, result_paths: Sequence[Path]) -> list[Path]:
    dirs = {out_dir.resolve()} | {p.resolve().parent for p in result_paths}
    return sorted({g.resolve() for d in dirs for g in (d / "gifs").glob("**/*.gif")})


def _slug(*parts: str) -> str:
    """A file-name-safe stem: suites may be comma lists of task names."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", "_".join(parts))


def _rel(path: Path, base: Path) -> str:
    try:
        return os.path.relpath(path, base)
    except ValueError:  # different drive (Windows)
        return str(path)


def difference_section(records: Sequence[EpisodeRecord], a: str, b: str) -> str:
    """``a``'s success minus ``b``'s per split (main evaluation, no ablation), paired by
    scene (task, camera, initial state) with a bootstrap over scenes and runs."""
    labels = sorted({r.model for r in records})
    missing = [m for m in (a, b) if m not in labels]
    if missing:
        raise UserError(f"compare: no episodes of {missing}; the results hold {labels}")
    lines = [
        f"### {a} - {b}, paired by scene",
        "",
        "Every run meets the same scenes, and some fail for all of them: the interval "
        "resamples the scenes both models met and each model's runs (95 % bootstrap; "
        "`icwm.eval.stats.clustered_difference`). Points of success.",
        "",
        f"| split | {a} - {b} | scenes | runs |",
        "|---|---|---|---|",
    ]
    of_a = [r for r in records if r.model == a]
    of_b = [r for r in records if r.model == b]
    for split in ("seen", "unseen"):
        d = paired_difference(of_a, of_b, split)
        if d is None:
            continue
        lines.append(f"| {split} | {d.pct_ci()} | {d.cells} | {d.runs[0]} / {d.runs[1]} |")
    return "\n".join(lines)


def build_report(
    result_paths: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    make_figures: bool = True,
    title: str = "icwm evaluation report",
    compare: Sequence[str] = (),
) -> Path:
    """Write ``report.md``, ``results.csv`` and ``figures/*.png`` into ``out_dir``;
    ``compare`` (two model labels) adds their paired difference."""
    paths = [Path(p) for p in result_paths]
    if not paths:
        raise UserError("no results files given: pass one or more results .jsonl files")
    out = Path(out_dir)
    records = list(iter_records(paths))
    if not records:
        raise UserError(f"the results files hold no episodes: {', '.join(map(str, paths))}")
    compared = difference_section(records, *compare) if compare else ""  # refuse bad labels first
    summary = summarize(records)
    write_text_atomic(out / "results.csv", tables.csv_table(summary))

    n_err = sum(r.error is not None for r in records)
    md = [
        f"# {title}",
        "",
        f"{len(records)} episodes from {len(paths)} results file(s); "
        f"{n_err} crashed (counted as failures). Success % with 95% Wilson intervals; "
        "`*` marks viewpoints held out from training. Averages pool the episodes of a "
        "split. Full numbers: `results.csv`.",
    ]
    for suite in summary.suites():
        md += ["", f"## {suite}", "", tables.main_table(summary, suite)]
        if make_figures:
            for name, fn in (("polar", figures.polar_success), ("splits", figures.split_bars)):
                png = fn(summary, suite, out / "figures" / f"{_slug(suite, name)}.png")
                md += ["", f"![{suite} {name}]({_rel(png, out)})"]
    for factor in ("ablation", "strategy"):
        for title_, table in tables.comparison_tables(summary, factor):
            md += ["", f"### {title_}", "", table]
        if make_figures:
            groups = sorted(tables.factor_groups(summary, factor).items())
            for (suite, model, other), conds in groups:
                split = tables.comparison_split(summary, conds)
                png = figures.factor_bars(
                    summary, conds, factor, split,
                    out / "figures" / f"{_slug(suite, model, other, factor)}.png",
                )  # fmt: skip
                md += ["", f"![{suite} {model} {factor}]({_rel(png, out)})"]

    if compared:
        md += ["", compared]
    for hook in _SECTION_HOOKS:
        section = hook(summary, out)
        if section:
            md += ["", section.strip()]
    for f in _analysis_files(out, paths):
        md += ["", f.read_text(encoding="utf-8").strip()]
    gifs = _gifs(out, paths)
    if gifs:
        md += ["", "## Rollouts", ""] + [f"- [{g.stem}]({_rel(g, out)})" for g in gifs]
    return write_text_atomic(out / "report.md", "\n".join(md) + "\n")
