"""``run_pipeline(cfg)``: the cross-view experiment end to end, stage by stage.

demos -> multi-view render (-> probe pools) -> FAST tokenizer -> train mv / exp / icwm ->
evaluate each on the seen + unseen azimuths -> ICWM context ablations -> report.md.
Every stage is cached under ``<out>/stages`` (see ``icwm.pipeline.stages``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from icwm.io import write_json_atomic
from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.layout import Layout, runs
from icwm.pipeline.schedule import run_stages
from icwm.pipeline.stages import StageRunner, config_hash
from icwm.pipeline.steps import plan, result_files


def _final_tables(summary, suites: list[str]) -> str:
    from icwm.eval import tables

    parts = []
    for suite in suites:
        parts += [f"## {suite}", "", tables.main_table(summary, suite), ""]
    for title, table in tables.comparison_tables(summary, "ablation"):
        parts += [f"### {title}", "", table, ""]
    return "\n".join(parts)


def write_report(
    cfg: PipelineConfig, runner: StageRunner, lay: Layout, show: bool, elapsed_s: float
) -> Path:
    """report.md (+ results.csv, figures/) in the output folder, with the quickstart's
    section (preset, reading of the numbers, time per stage; ``elapsed_s``: this
    invocation's wall time from its first stage); ``show`` prints the final tables to the
    terminal."""
    from icwm.eval.aggregate import summarize
    from icwm.eval.report import build_report
    from icwm.eval.results import iter_records
    from icwm.pipeline.science import science_section
    from icwm.pipeline.summary import parameter_count, reading, write_section

    files = [p for p in result_files(cfg, lay) if p.exists()]
    summary = summarize(iter_records(files))
    params = parameter_count(lay.run_dir(runs(cfg)[-1][2]))
    section = science_section(cfg, lay)
    write_section(
        cfg, summary, runner.timings, lay.root / "analysis_quickstart.md", params, section,
        elapsed_s,
    )  # fmt: skip
    title = f"icwm quickstart ({cfg.preset} preset)"
    path = build_report([str(p) for p in files], lay.root, title=title)
    if show:
        print("\n" + _final_tables(summary, summary.suites()))
        for suite in summary.suites():
            print("\n".join(reading(summary, suite)))
        if section:
            print("\n" + "\n".join(section))
    return path


def run_pipeline(cfg: PipelineConfig) -> Path:
    """Run (or resume) every stage of ``cfg`` and write the report; returns report.md.
    ``cfg.dry_run``: print the stages with their estimated costs instead; nothing runs."""
    if cfg.dry_run:
        from icwm.pipeline.dryrun import print_dry_run

        print_dry_run(cfg)
        return Path(cfg.out) / "report.md"
    lay = Layout(Path(cfg.out))
    lay.root.mkdir(parents=True, exist_ok=True)
    # the tokenizer stage holds paths: written as strings
    config = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    write_json_atomic(lay.root / "config.json", config)
    runner = StageRunner(lay.root, force=cfg.force)
    stages = plan(cfg, lay)
    print(f"quickstart ({cfg.preset}): {len(stages) + 1} stages into {lay.root}")
    t0 = time.perf_counter()
    run_stages(stages, runner, cfg.train.jobs)

    # The report is cheap and prints the final tables: it always runs.
    digest = config_hash("report", [s.digest for s in stages])
    report = lambda: write_report(cfg, runner, lay, True, time.perf_counter() - t0)  # noqa: E731
    runner.run("report", digest, report, cache=False)
    # Once more, quietly, so the time table in report.md has the report stage too.
    elapsed = time.perf_counter() - t0
    report_path = write_report(cfg, runner, lay, show=False, elapsed_s=elapsed)
    times = {t.name: dataclasses.asdict(t) for t in runner.timings}
    write_json_atomic(lay.root / "stage_times.json", times)
    print("\n" + "\n".join(f"{t.name:>24}  {t.wall_s:8.1f} s" for t in runner.timings))
    print(f"elapsed: {elapsed:.0f} s ({elapsed / 60:.1f} min), first stage to the report")
    print(f"report: {report_path}")
    return report_path
