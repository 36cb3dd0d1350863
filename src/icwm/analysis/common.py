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
import functools
import io
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from icwm.envs.psi import resolve_azimuths
from icwm.errors import UserError
from icwm.eval.backend import TabletopBackend
from icwm.eval.conditions import DEFAULTS, Resolved, resolve_conditions
from icwm.eval.config import EvalConfig
from icwm.eval.results import EpisodeRecord, ResultStore
from icwm.eval.stats import Rate, rate
from icwm.io import write_text_atomic

TINY_CAVEAT = (
    "Numbers from small, briefly trained models on little data mean little: read them as a "
    "check that the pipeline runs and is consistent, not as a reproduction of the paper."
)


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """The closed-loop protocol an analysis evaluates under (see ``icwm eval``): the config
    base every analysis shares. The fields left at "the checkpoint's" (suite "", n_probes
    and execute_steps None) take its training conditions (``icwm.eval.conditions``); one
    given with another value is an error unless ``allow_overrides``, and the report's
    preamble lists every override."""

    suite: str = ""  # suite, task or comma list (icwm.envs.tasks); "": the checkpoint's
    azimuths: str = "heldout"  # train | heldout | all | comma list of degrees
    episodes: int = 10  # per task and viewpoint
    max_steps: int = 0  # 0: the task family's limit
    # probing actions per episode (the pool context is drawn from); None: the checkpoint's
    n_probes: int | None = None
    execute_steps: int | None = None  # actions run per predicted chunk; None: the checkpoint's
    seed: int = 7
    workers: int = 0  # 0: all cores; 1: in this process
    allow_overrides: bool = False  # evaluate under settings the checkpoint was not trained on

    def __post_init__(self) -> None:
        if self.episodes < 1 or (self.n_probes is not None and self.n_probes < 1):
            raise ValueError("need episodes >= 1 and n_probes >= 1")
        if self.workers < 0 or (self.execute_steps is not None and self.execute_steps < 0):
            raise ValueError("need workers >= 0 and execute_steps >= 0")
        resolve_azimuths(self.azimuths)  # fail early on a bad split name


def results_path(out_dir: str | os.PathLike) -> Path:
    return Path(out_dir) / "results.jsonl"


def _settings_config(ev: EvalSettings, checkpoint: str, **fields: Any) -> EvalConfig:
    return EvalConfig(
        checkpoint=checkpoint, suite=ev.suite, azimuths=ev.azimuths, episodes=ev.episodes,
        max_steps=ev.max_steps, n_probes=ev.n_probes, execute_steps=ev.execute_steps,
        seed=ev.seed, workers=ev.workers, allow_overrides=ev.allow_overrides, **fields,
    )  # fmt: skip


@functools.cache
def _conditions(ev: EvalSettings, checkpoint: str) -> tuple[EvalConfig, Resolved]:
    return resolve_conditions(_settings_config(ev, checkpoint))


def conditions(ev: EvalSettings, checkpoint: str) -> Resolved:
    """What ``checkpoint`` is evaluated under with the user's settings ``ev`` (its training
    conditions where ``ev`` leaves them open; ConditionsMismatch on an unasked mismatch)."""
    return _conditions(ev, checkpoint)[1]


def resolved_settings(ev: EvalSettings, checkpoint: str) -> EvalConfig:
    """The EvalConfig of ``ev`` on ``checkpoint`` with every open field filled in (for the
    analyses that build their own envs: suite, obs mode, image size, camera, n_probes)."""
    return _conditions(ev, checkpoint)[0]


def tabletop_layout(ev: EvalSettings, checkpoint: str) -> str:
    """The tabletop layout (box | disc) of the scenes ``checkpoint`` is evaluated in."""
    backend = resolved_settings(ev, checkpoint).backend
    if isinstance(backend, TabletopBackend):
        return backend.layout
    raise UserError(
        f"checkpoint {checkpoint} is evaluated with backend {backend!r}: this analysis "
        "perturbs the tabletop (box or disc layout) only"
    )


def eval_config(
    ev: EvalSettings, checkpoint: str, out_dir: str | os.PathLike, label: str, **overrides: Any
) -> EvalConfig:
    """The EvalConfig of one labelled condition; ``overrides`` are EvalConfig fields.

    The user's settings are checked against the checkpoint's conditions first (so a
    mismatch they did not allow is an error); what the analysis itself changes (a
    perturbed backend, a strategy, a context size) is then applied on top."""
    base = resolved_settings(ev, checkpoint)
    fields = dict(label=label, out=str(results_path(out_dir)), **overrides)
    changes_conditions = any(k in DEFAULTS for k in overrides)
    return dataclasses.replace(base, allow_overrides=base.allow_overrides or changes_conditions,
                               **fields)  # fmt: skip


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


def provenance(
    checkpoints: dict[str, str], ev: EvalSettings | None, extra: str = "",
    closed_loop: bool = True,
) -> str:  # fmt: skip
    """The preamble every analysis opens with: which models, how much data, how many
    episodes (``closed_loop``), the conditions each model ran under with every override,
    and the caveat about small models."""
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
        head = (f"- evaluation: azimuths `{ev.azimuths}`, {ev.episodes} episode(s) per task "
                f"and viewpoint, seed {ev.seed}; each" if closed_loop else "- each")  # fmt: skip
        lines.append(
            f"{head} model under the conditions it was trained for (marked where inferred, "
            "defaulted or given instead):"
        )
        for role, path in checkpoints.items():
            if path:
                lines.append(f"  - {role} {conditions(ev, path).describe()}")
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


def tasks_of(ev: EvalSettings, checkpoint: str) -> tuple[str, ...]:
    """The tasks ``checkpoint`` is evaluated on (its training tasks unless ``ev`` says)."""
    from icwm.envs.tasks import resolve_tasks

    return tuple(resolve_tasks(resolved_settings(ev, checkpoint).suite))


def rig(ev: EvalSettings, checkpoint: str, azimuths: str | None = None) -> list:
    """SystemConfigs of ``azimuths`` (default ``ev.azimuths``) at the checkpoint's camera."""
    from icwm.envs.psi import CameraConfig, SystemConfig, camera_rig

    rs = resolved_settings(ev, checkpoint)
    camera = CameraConfig(elevation_deg=rs.elevation_deg, distance=rs.distance,
                          fovy_deg=rs.fovy_deg)  # fmt: skip
    return camera_rig(azimuths or ev.azimuths, SystemConfig(camera=camera))


def tabletop_config(ev: EvalSettings, checkpoint: str, task: str, psi, **fields: Any):
    """The TabletopConfig of one scene under the checkpoint's conditions (layout, obs
    mode, image size), for the analyses that step an env themselves."""
    from icwm.envs.tabletop import TabletopConfig

    rs = resolved_settings(ev, checkpoint)
    return TabletopConfig(task=task, psi=psi, obs_mode=rs.obs_mode,
                          image_size=max(64, rs.image_size),
                          layout=tabletop_layout(ev, checkpoint), **fields)  # fmt: skip
