"""``icwm analyze probing``: ICWM with context from each probing strategy, next to MV.

Strategies (``icwm.envs.probing``): ``random`` (a random target in the workspace box),
``xy`` (horizontal only), ``z`` (vertical only), ``r`` (orientation only). Each is its own
condition ``icwm@<strategy>`` in ``<out_dir>/results.jsonl``; MV reads no context, so it is
evaluated once (the strategy does not apply). Output: ``analysis_probing.md`` and
``probing_success.csv`` (successes / trials per viewpoint).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from icwm.analysis.common import (
    EvalSettings,
    csv_text,
    eval_config,
    evaluate,
    md_table,
    provenance,
    resolved_settings,
    success,
    view_table,
    write_outputs,
)
from icwm.envs.probe_targets import ProbeStrategy
from icwm.envs.psi import resolve_azimuths
from icwm.eval.config import STRATEGIES


@dataclasses.dataclass(frozen=True)
class ProbingConfig:
    """ICWM under random / xy / z / r probing on the held-out viewpoints, next to MV."""

    icwm: str  # ICWM training run dir
    mv: str = ""  # MV training run dir ("" to leave MV out)
    out_dir: str = "runs/analysis"
    strategies: tuple[ProbeStrategy, ...] = STRATEGIES
    eval: EvalSettings = EvalSettings()

    def __post_init__(self) -> None:
        bad = [s for s in self.strategies if s not in STRATEGIES]
        if bad or not self.strategies:
            raise ValueError(f"unknown probing strategies {bad}; valid: {', '.join(STRATEGIES)}")


def probing(cfg: ProbingConfig) -> Path:
    ev, out = cfg.eval, cfg.out_dir
    conditions = []
    if cfg.mv:
        conditions.append(("MV", evaluate(eval_config(ev, cfg.mv, out, "mv"))))
    for strategy in cfg.strategies:
        c = eval_config(ev, cfg.icwm, out, f"icwm@{strategy}", strategy=strategy)
        conditions.append((f"ICWM ({strategy})", evaluate(c)))
    azimuths = sorted(resolve_azimuths(ev.azimuths))
    header, rows, csv_rows = view_table(conditions, azimuths)
    ref = success(dict(conditions)[f"ICWM ({cfg.strategies[0]})"]).rate
    header.append(f"Δ vs {cfg.strategies[0]} (pts)")
    for row, (_, recs) in zip(rows, conditions, strict=True):
        row.append(f"{100 * (success(recs).rate - ref):+.1f}")
    n_probes = resolved_settings(ev, cfg.icwm).n_probes
    md = [
        "## Analysis: probing strategies",
        "",
        provenance({"ICWM": cfg.icwm, "MV": cfg.mv}, ev),
        "",
        "Success % per viewpoint; the context of every ICWM row comes from a pool of "
        f"{n_probes} probes of that strategy (random: a target anywhere in the workspace "
        "box; xy: horizontal moves; z: vertical; r: orientation only). MV reads no context.",
        "",
        md_table(header, rows),
    ]
    table = csv_text(["condition", "azimuth", "successes", "trials"], csv_rows)
    return write_outputs(out, "probing", "\n".join(md), {"success": table})
