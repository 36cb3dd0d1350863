"""``icwm analyze sweep``: success along each axis of psi, one axis at a time.

For every axis given (azimuth, elevation, distance, field of view, link scale, spacer)
each value is evaluated with every other axis at the nominal setting, for every model.
A model may be several checkpoints (training seeds, ``icwm run --preset science``'s
``checkpoints/icwm_s0,icwm_s1,...``): their episodes are pooled and the per-seed rates
listed. Writes one table (Markdown + CSV) and one figure per axis.

Conditions are labelled ``<model>#<seed index>@<axis>=<value>`` in
``<out_dir>/results.jsonl``, so a rerun resumes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from icwm.analysis.backends import perturbed_backend
from icwm.analysis.common import (
    EvalSettings,
    csv_text,
    evaluate,
    md_table,
    provenance,
    success,
    tabletop_layout,
    write_outputs,
)
from icwm.envs.tasks import LayoutName
from icwm.eval.backend import TabletopBackend
from icwm.eval.config import EvalConfig
from icwm.io import save_figure

Axis = Literal["azimuth", "elevation", "distance", "fov", "link_scale", "spacer_mm"]
AXIS_LABELS = {
    "azimuth": "camera azimuth (deg)",
    "elevation": "camera elevation (deg)",
    "distance": "camera distance (m)",
    "fov": "field of view (deg)",
    "link_scale": "link length scale",
    "spacer_mm": "flange spacer (mm, unknown to the controller)",
}


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Success of several models along psi's axes, one axis at a time."""

    # label=run_dir[,run_dir...] per model, e.g. "mv=runs/s/checkpoints/mv_s0,runs/s/...";
    # the run dir "expert" evaluates the scripted expert instead
    models: tuple[str, ...] = ()
    out_dir: str = "runs/analysis/sweep"
    suite: str = ""  # "": each checkpoint's training tasks (the expert: reach_red_block)
    azimuths: tuple[float, ...] = (30, 45, 60, 90, 120, 135, 225, 240, 255, 270, 285, 300, 315)
    elevations: tuple[float, ...] = (20, 27.5, 35, 42.5, 50)
    distances: tuple[float, ...] = (1.0, 1.15, 1.3, 1.45, 1.6)
    fovs: tuple[float, ...] = (35, 45, 55)
    link_scales: tuple[float, ...] = ()  # e.g. 1.0,0.9,0.8,0.7 (box layout only)
    spacers_mm: tuple[float, ...] = ()  # e.g. 0,20,40,80 (box layout only)
    # The azimuths the non-azimuth axes are evaluated on (the training views by default).
    at_azimuths: str = "train"
    # Nominal values of the other axes; None: each checkpoint's training camera.
    elevation_deg: float | None = None
    distance: float | None = None
    fovy_deg: float | None = None
    episodes: int = 5  # per task, viewpoint and value
    execute_steps: int | None = None  # actions run per predicted chunk; None: the checkpoint's
    n_probes: int | None = None  # None: the checkpoint's
    layout: Literal["", LayoutName] = ""  # "": each checkpoint's
    allow_overrides: bool = False  # suite / execute_steps / ... other than a checkpoint's
    seed: int = 7
    workers: int = 0

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("--models is required: one or more label=run_dir[,run_dir...]")
        for spec in self.models:
            label, _, dirs = spec.partition("=")
            if not label or not dirs:
                raise ValueError(f"model {spec!r}: write label=run_dir[,run_dir...]")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if (self.link_scales or self.spacers_mm) and self.layout == "disc":
            raise ValueError("link_scales / spacers_mm perturb the box-layout tabletop only")

    def model_runs(self) -> dict[str, list[str]]:
        return {s.partition("=")[0]: s.partition("=")[2].split(",") for s in self.models}

    def axes(self) -> dict[str, tuple[float, ...]]:
        values = {
            "azimuth": self.azimuths, "elevation": self.elevations, "distance": self.distances,
            "fov": self.fovs, "link_scale": self.link_scales, "spacer_mm": self.spacers_mm,
        }  # fmt: skip
        return {axis: tuple(v) for axis, v in values.items() if v}


MORPHOLOGY = ("link_scale", "spacer_mm")


def settings(cfg: SweepConfig):
    """The shared analysis settings of this sweep (to resolve a checkpoint's conditions)."""
    return EvalSettings(suite=cfg.suite, azimuths=cfg.at_azimuths, episodes=cfg.episodes,
                        n_probes=cfg.n_probes, execute_steps=cfg.execute_steps, seed=cfg.seed,
                        allow_overrides=cfg.allow_overrides)  # fmt: skip


def _box_only(cfg: SweepConfig, run: str) -> str:
    """The layout of ``run``'s scenes, which a morphology axis needs to be the box."""
    layout = cfg.layout or ("box" if run == "expert" else tabletop_layout(settings(cfg), run))
    if layout != "box":
        raise ValueError("link_scales / spacers_mm perturb the box-layout tabletop only")
    return layout


def condition(cfg: SweepConfig, run: str, label: str, axis: str, value: float) -> EvalConfig:
    """The evaluation of one checkpoint at one value of one axis."""
    camera = {"elevation_deg": cfg.elevation_deg, "distance": cfg.distance,
              "fovy_deg": cfg.fovy_deg}  # fmt: skip
    expert = run == "expert"  # the scripted expert: a check of the sweep itself
    azimuths = cfg.at_azimuths
    backend = TabletopBackend(cfg.layout or "box")  # the default: "the checkpoint's layout"
    if axis == "azimuth":
        azimuths = f"{value:g}"
    elif axis == "elevation":
        camera["elevation_deg"] = value
    elif axis == "distance":
        camera["distance"] = value
    elif axis == "fov":
        camera["fovy_deg"] = value
    elif axis == "link_scale":
        backend = perturbed_backend(link_scale=value, layout=_box_only(cfg, run))
    else:
        backend = perturbed_backend(spacer_m=value / 1000, layout=_box_only(cfg, run))
    return EvalConfig(
        checkpoint="" if expert else run, policy="expert" if expert else "model",
        suite=cfg.suite or ("reach_red_block" if expert else ""), azimuths=azimuths,
        episodes=cfg.episodes, allow_overrides=cfg.allow_overrides or axis in MORPHOLOGY,
        seed=cfg.seed, n_probes=cfg.n_probes,
        execute_steps=2 if expert and cfg.execute_steps is None else cfg.execute_steps,
        label=f"{label}@{axis}={value:g}", out=str(Path(cfg.out_dir) / "results.jsonl"),
        workers=cfg.workers, backend=backend, **camera,
    )  # fmt: skip


def _nominal(cfg: SweepConfig) -> str:
    parts = [f"{name} {v:g}" for name, v in (("elevation", cfg.elevation_deg),
             ("distance", cfg.distance), ("fov", cfg.fovy_deg)) if v is not None]  # fmt: skip
    return ", ".join(parts) if parts else "each checkpoint's training camera"


def _figure(axis: str, values, rates: dict[str, list], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for i, (model, rs) in enumerate(rates.items()):
        y = [100 * r.rate for r in rs]
        ax.plot(values, y, "o-", color=f"C{i}", label=model)
        ax.fill_between(values, [100 * r.low for r in rs], [100 * r.high for r in rs],
                        color=f"C{i}", alpha=0.15, linewidth=0)  # fmt: skip
    ax.set(xlabel=AXIS_LABELS[axis], ylabel="success % (95% CI)", ylim=(0, 100))
    ax.legend()
    save_figure(fig, path)


def sweep(cfg: SweepConfig) -> Path:
    out = Path(cfg.out_dir)
    models = cfg.model_runs()
    runs = {f"{label} #{i}": run for label, dirs in models.items()
            for i, run in enumerate(dirs) if run != "expert"}  # fmt: skip
    experts = [label for label, dirs in models.items() if "expert" in dirs]
    md = [
        "## Analysis: psi sweep",
        "",
        provenance(runs, settings(cfg),
                   f"each axis swept with the others at {_nominal(cfg)}; non-azimuth axes on "
                   f"the `{cfg.at_azimuths}` azimuths; rates pool a model's seeds (per-seed "
                   "rates in brackets)" + (f"; the scripted expert: {', '.join(experts)}"
                                           if experts else "")),
        "",
    ]  # fmt: skip
    tables = {}
    for axis, values in cfg.axes().items():
        rates: dict[str, list] = {label: [] for label in models}
        rows, csv_rows = [], []
        for value in values:
            row = [f"{value:g}"]
            for label, dirs in models.items():
                per_seed = [
                    evaluate(condition(cfg, run, f"{label}#{i}", axis, value))
                    for i, run in enumerate(dirs)
                ]
                pooled = success([r for recs in per_seed for r in recs])
                rates[label].append(pooled)
                seeds = " / ".join(success(recs).pct(0) for recs in per_seed)
                row.append(pooled.pct_ci() + (f" ({seeds})" if len(dirs) > 1 else ""))
                csv_rows.append([f"{value:g}", label, pooled.successes, pooled.trials])
            rows.append(row)
        _figure(axis, list(values), rates, out / f"sweep_{axis}.png")
        md += [f"### {AXIS_LABELS[axis]}", "", md_table([axis, *models], rows), "",
               f"![{axis}](sweep_{axis}.png)", ""]  # fmt: skip
        tables[axis] = csv_text(["value", "model", "successes", "trials"], csv_rows)
    return write_outputs(out, "sweep", "\n".join(md), tables)
