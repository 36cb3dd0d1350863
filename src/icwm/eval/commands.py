"""``icwm eval`` and ``icwm report``."""

from __future__ import annotations

from pathlib import Path

from icwm.eval.config import EvalConfig, ReportConfig
from icwm.eval.harness import run_evaluation
from icwm.eval.report import build_report
from icwm.eval.results import ResultStore
from icwm.eval.stats import rate
from icwm.registry import register

__all__ = ["EvalConfig", "ReportConfig", "evaluate", "report", "run_evaluation", "PRESETS"]

# Renamed flags, accepted for one release with a deprecation message (icwm.registry).
RENAMED_FLAGS = {"--camera-distance": "--distance"}

PRESETS: dict[str, EvalConfig] = {
    # The scripted expert through the harness: checks the env, tasks and harness agree.
    "expert-smoke": EvalConfig(
        policy="expert",
        suite="reach",
        azimuths="30,45",
        episodes=5,
        workers=1,
        out="runs/eval/expert_smoke.jsonl",
    ),  # fmt: skip
    # The paper's cross-view protocol on every tabletop task: 14 views x 50 states. (It was
    # "paper", which is also the train preset of the paper's recipe: one name, one preset.)
    "paper-protocol": EvalConfig(
        checkpoint="runs/train/icwm",
        suite="all",
        azimuths="all",
        episodes=50,
        out="runs/eval/icwm_all.jsonl",
    ),  # fmt: skip
}
register("eval", PRESETS, renamed={"paper": "paper-protocol"})  # icwm.registry


def evaluate(cfg: EvalConfig) -> None:
    """Closed-loop evaluation across viewpoints; appends one JSON line per episode to
    --out and resumes from it (episodes already there are skipped)."""
    path = run_evaluation(cfg)
    recs = ResultStore(path).records()
    for split in ("seen", "unseen", "other"):
        mine = [r for r in recs if r.split == split]
        if mine:
            r = rate(sum(x.success for x in mine), len(mine))
            print(f"{split:>6}: {r.successes}/{r.trials} = {r.pct_ci()} % (95% Wilson)")
    errors = sum(r.error is not None for r in recs)
    print(f"results: {path} ({len(recs)} episodes, {errors} crashed)")
    print(f"next: icwm report --results {path} --out-dir {Path(path).parent / 'report'}")


def report(cfg: ReportConfig) -> None:
    """Tables (Markdown + CSV, 95% Wilson intervals) and PNG figures from results files."""
    path = build_report(
        cfg.results, cfg.out_dir, make_figures=cfg.figures, title=cfg.title, compare=cfg.compare
    )
    print(path.read_text())
    print(f"report: {path}")
