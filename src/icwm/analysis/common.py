"""What every ``icwm analyze`` command shares: evaluation settings, running the harness for
one labelled condition, success tables (Markdown + CSV) and the provenance paragraph.

Every analysis appends its episodes to ``<out_dir>/results.jsonl`` with a label that names
the condition (``icwm``, ``icwm@xy``, ``mv+context``, ...), so a rerun resumes where it
stopped and ``icwm report --results <out_dir>/results.jsonl --out-dir <out_dir>`` shows the
raw per-viewpoint tables next to the ``analysis_<name>.md`` sections written here.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from icwm.envs.psi import resolve_azimuths
from icwm.eval.config import EvalConfig
from icwm.eval.report import write_text_atomic
from icwm.eval.results import EpisodeRecord, ResultStore
from icwm.eval.stats import Rate, rate

TINY_CAVEAT = (
    "Numbers from small, briefly trained models on little data mean little: read them as a "
    "check that the pipeline runs and is consistent, not as a reproduction of the paper."
)


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """The closed-loop protocol an analysis evaluates under (see ``icwm eval``)."""

    suite: str = "reach"  # suite, task or comma list (icwm.envs.tasks)
    azimuths: str = "heldout"  # train | heldout | all | comma list of degrees
    episodes: int = 10  # per task and viewpoint
    max_steps: int = 0  # 0: the task family's limit
    n_probes: int = 20  # probing actions per episode (the pool context is drawn from)
    seed: int = 7
    workers: int = 0  # 0: all cores; 1: in this process

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.n_probes < 1 or self.workers < 0:
            raise ValueError("need episodes >= 1, n_probes >= 1 and workers >= 0")
        resolve_azimuths(self.azimuths)  # fail early on a bad split name


def results_path(out_dir: str | os.PathLike) -> Path:
    return Path(out_dir) / "results.jsonl"


def eval_config(
    ev: EvalSettings, checkpoint: str, out_dir: str | os.PathLike, label: str, **overrides: Any
) -> EvalConfig:
    """The EvalConfig of one labelled condition; ``overrides`` are EvalConfig fields."""
    fields = dict(
        checkpoint=checkpoint, suite=ev.suite, azimuths=ev.azimuths, episodes=ev.episodes,
        max_steps=ev.max_steps, n_probes=ev.n_probes, seed=ev.seed, workers=ev.workers,
        label=label, out=str(results_path(out_dir)),
    )  # fmt: skip
    fields.update(overrides)
    return EvalConfig(**fields)


def evaluate(cfg: EvalConfig, policy=None, show_progress: bool = True) -> list[EpisodeRecord]:
    """Run (or resume) one condition and return exactly its records."""
    from icwm.eval.harness import run_evaluation

    path = run_evaluation(cfg, show_progress=show_progress, policy=policy)
    azimuths = set(resolve_azimuths(cfg.azimuths))
    episodes = range(cfg.first_episode, cfg.first_episode + cfg.episodes)
    return [
        r
        for r in ResultStore(path).records()
        if r.model == cfg.label
        and r.ablation == cfg.ablation
        and r.strategy == cfg.strategy
        and round(r.azimuth_deg % 360.0, 6) in azimuths
        and r.episode in episodes
    ]


def success(records: Sequence[EpisodeRecord]) -> Rate:
    return rate(sum(r.success for r in records), len(records))


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
    return "\n".join(lines)


def csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def view_table(
    conditions: Sequence[tuple[str, Sequence[EpisodeRecord]]], azimuths: Sequence[float]
) -> tuple[list[str], list[list[str]], list[list[Any]]]:
    """Success % per viewpoint and pooled, one row per condition.

    Returns (header, markdown rows, CSV rows); CSV rows carry successes and trials so the
    table can be re-aggregated."""
    header = ["condition"] + [f"{a:g}°" for a in azimuths] + ["avg [95% CI]"]
    md_rows, csv_rows = [], []
    for name, recs in conditions:
        cells = []
        for az in azimuths:
            r = success([x for x in recs if round(x.azimuth_deg % 360, 6) == round(az, 6)])
            cells.append(r.pct())
            csv_rows.append([name, f"{az:g}", r.successes, r.trials])
        pooled = success(recs)
        md_rows.append([name, *cells, pooled.pct_ci()])
        csv_rows.append([name, "avg", pooled.successes, pooled.trials])
    return header, md_rows, csv_rows


def checkpoint_summary(checkpoint: str) -> dict[str, Any]:
    """Model and training-data facts of a run directory, for the provenance paragraph."""
    from icwm.train.checkpoint import resolve_checkpoint

    ckpt = resolve_checkpoint(checkpoint)
    cfg = json.loads((ckpt / "config.json").read_text())
    model, data = cfg.get("model", {}), cfg.get("data", {})
    small = model.get("small", model)  # configs saved before ModelConfig.small are flat
    info: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "variant": model.get("variant"),
        "backbone": model.get("backbone"),
        "obs_mode": model.get("obs_mode"),
        "size": f"d_model {small.get('d_model')}, {small.get('n_layer')} layers",
        "train_steps": cfg.get("steps"),
        "batch_size": cfg.get("batch_size"),
        "dataset": data.get("path"),
        "views": data.get("views"),
    }
    try:
        from icwm.data.store import EpisodeStore

        info["dataset_episodes"] = len(EpisodeStore(data["path"]).episode_ids())
    except Exception:  # noqa: BLE001 - the dataset may live on another machine
        info["dataset_episodes"] = "unknown (dataset not found here)"
    return info


def provenance(checkpoints: dict[str, str], ev: EvalSettings | None, extra: str = "") -> str:
    """The paragraph every analysis opens with: which models, how much data, how many
    episodes, and the caveat about small models."""
    lines = []
    for role, path in checkpoints.items():
        if not path:
            continue
        s = checkpoint_summary(path)
        lines.append(
            f"- {role}: `{s['checkpoint']}` ({s['variant']}, {s['backbone']} backbone, "
            f"{s['size']}, {s['obs_mode']}); trained {s['train_steps']} steps x batch "
            f"{s['batch_size']} on `{s['dataset']}` ({s['dataset_episodes']} episodes, "
            f"views {s['views']})"
        )
    if ev is not None:
        lines.append(
            f"- evaluation: suite `{ev.suite}`, azimuths `{ev.azimuths}`, {ev.episodes} "
            f"episode(s) per task and viewpoint, {ev.n_probes} probes, seed {ev.seed}"
        )
    if extra:
        lines.append(f"- {extra}")
    return "\n".join(lines + ["", f"*{TINY_CAVEAT}*"])


def write_outputs(
    out_dir: str | os.PathLike, name: str, markdown: str, tables: dict[str, str]
) -> Path:
    """``analysis_<name>.md`` plus ``<name>_<table>.csv`` files, each written atomically."""
    out = Path(out_dir)
    for table, text in tables.items():
        write_text_atomic(out / f"{name}_{table}.csv", text)
    path = write_text_atomic(out / f"analysis_{name}.md", markdown.strip() + "\n")
    print(f"analysis {name}: {path}")
    return path
