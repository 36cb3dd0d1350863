"""The semantic and morphology analyses: MV and ICWM under scene / robot perturbations.

``icwm analyze semantic``: distractor objects on the table and unseen table textures.
``icwm analyze morphology``: link lengths scaled to 100/90/80/70% (the models should be
trained on demos recorded at 100% and 70%: ``icwm data collect --link-scale 0.7``) and
flange spacers of 20/40/80 mm that the controller does not know about (it still servoes
the nominal TCP, so the gripper ends up ``spacer`` lower than commanded).

Every (model, perturbation) pair is one condition ``<model>@<perturbation>`` in
``<out_dir>/results.jsonl``, evaluated through ``icwm.analysis.backends``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from icwm.analysis.backends import Perturbation, perturbed_backend
from icwm.analysis.common import (
    EvalSettings,
    csv_text,
    eval_config,
    evaluate,
    md_table,
    provenance,
    success,
    tabletop_layout,
    write_outputs,
)
from icwm.envs.psi import LINK_SCALE_SPLITS, SPACERS_M
from icwm.io import save_figure

UNSEEN_TEXTURES = ("unseen_dark", "unseen_blue_checker", "unseen_gradient")


def run_grid(models: dict[str, str], conditions: dict[str, Perturbation], ev, out_dir):
    """-> {(model, condition): records}; models {label: checkpoint} ('' = skipped)."""
    results = {}
    for model, ckpt in models.items():
        if not ckpt:
            continue
        for cond, p in conditions.items():
            fields = dataclasses.asdict(p) | {"layout": tabletop_layout(ev, ckpt)}
            cfg = eval_config(ev, ckpt, out_dir, f"{model.lower()}@{cond}",
                              backend=perturbed_backend(**fields))  # fmt: skip
            results[(model, cond)] = evaluate(cfg)
    return results


def grid_tables(results, conditions) -> tuple[str, str]:
    """(markdown: rows models x columns conditions, CSV with successes / trials)."""
    models = list(dict.fromkeys(m for m, _ in results))
    rows, csv_rows = [], []
    for m in models:
        row = [m]
        for c in conditions:
            r = success(results[(m, c)])
            row.append(r.pct_ci())
            csv_rows.append([m, c, r.successes, r.trials])
        rows.append(row)
    return md_table(["model", *conditions], rows), csv_text(
        ["model", "condition", "successes", "trials"], csv_rows
    )


def _obs_note(checkpoint: str) -> str:
    from icwm.analysis.common import checkpoint_summary

    if checkpoint and checkpoint_summary(checkpoint)["obs_mode"] == "keypoints":
        return ("these models observe keypoints (a perfect detector): textures and distractors "
                "are invisible to them, only physical interference of the distractors can "
                "matter. Use rgb models to test visual robustness.")  # fmt: skip
    return ""


@dataclasses.dataclass(frozen=True)
class SemanticConfig:
    """MV and ICWM with distractor objects and unseen table textures."""

    icwm: str  # ICWM training run dir
    mv: str = ""  # MV training run dir ("" to leave MV out)
    out_dir: str = "runs/analysis"
    distractors: tuple[int, ...] = (10,)  # distractor counts to test
    textures: tuple[str, ...] = UNSEEN_TEXTURES
    eval: EvalSettings = EvalSettings(azimuths="train")


def semantic(cfg: SemanticConfig) -> Path:
    conditions = {"clean": Perturbation()}
    conditions |= {f"{n} distractors": Perturbation(distractors=n) for n in cfg.distractors}
    conditions |= {f"texture {t}": Perturbation(table_texture=t) for t in cfg.textures}
    results = run_grid({"MV": cfg.mv, "ICWM": cfg.icwm}, conditions, cfg.eval, cfg.out_dir)
    md_grid, table = grid_tables(results, list(conditions))
    note = _obs_note(cfg.icwm)
    md = [
        "## Analysis: semantic perturbations",
        "",
        provenance({"ICWM": cfg.icwm, "MV": cfg.mv}, cfg.eval, note),
        "",
        "Success % [95% CI], pooled over the viewpoints; training used the default table "
        "and no distractors.",
        "",
        md_grid,
    ]
    return write_outputs(cfg.out_dir, "semantic", "\n".join(md), {"success": table})


@dataclasses.dataclass(frozen=True)
class MorphologyConfig:
    """MV and ICWM under link-length scales and unknown flange spacers."""

    icwm: str  # ICWM run dir, trained on link scales 1.0 and 0.7
    mv: str = ""  # MV run dir, same data
    out_dir: str = "runs/analysis"
    link_scales: tuple[float, ...] = LINK_SCALE_SPLITS["all"]
    spacers_mm: tuple[float, ...] = tuple(1000 * s for s in SPACERS_M)
    eval: EvalSettings = EvalSettings(azimuths="train")


def _figure(results, models, scales, spacers, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    for i, m in enumerate(models):
        a.plot([100 * s for s in scales],
               [100 * success(results[(m, f"links {100 * s:g}%")]).rate for s in scales],
               "o-", color=f"C{i}", label=m)  # fmt: skip
        b.plot([0, *spacers],
               [100 * success(results[(m, f"spacer {mm:g} mm")]).rate for mm in (0, *spacers)],
               "o-", color=f"C{i}", label=m)  # fmt: skip
    for s in LINK_SCALE_SPLITS["train"]:
        a.axvline(100 * s, color="0.85", zorder=0)
    a.set(xlabel="link length (% of nominal; grey: trained on)", ylabel="success %",
          ylim=(0, 100))  # fmt: skip
    a.invert_xaxis()
    b.set(xlabel="flange spacer (mm, unknown to the controller)")
    a.legend()
    save_figure(fig, path)


def morphology(cfg: MorphologyConfig) -> Path:
    scales, spacers = tuple(cfg.link_scales), tuple(s for s in cfg.spacers_mm if s > 0)
    conditions = {f"links {100 * s:g}%": Perturbation(link_scale=s) for s in scales}
    conditions |= {f"spacer {mm:g} mm": Perturbation(spacer_m=mm / 1000) for mm in (0, *spacers)}
    models = {"MV": cfg.mv, "ICWM": cfg.icwm}
    # "spacer 0 mm" is the unperturbed arm, i.e. "links 100%": one label, so evaluated once
    # (the second evaluate() call only resumes).
    spacer0 = conditions.pop("spacer 0 mm")
    results = run_grid(models, conditions, cfg.eval, cfg.out_dir)
    results |= {
        (m, "spacer 0 mm"): r
        for (m, c), r in run_grid(models, {"links 100%": spacer0}, cfg.eval, cfg.out_dir).items()
    }
    conditions["spacer 0 mm"] = spacer0
    links = [k for k in conditions if k.startswith("links")]
    spacer_cols = [f"spacer {mm:g} mm" for mm in (0, *spacers)]
    md_links, csv_links = grid_tables(results, links)
    md_spacers, csv_spacers = grid_tables(results, spacer_cols)
    present = [m for m, ckpt in models.items() if ckpt]
    _figure(results, present, scales, spacers, Path(cfg.out_dir) / "morphology.png")
    train = ", ".join(f"{100 * s:g}%" for s in LINK_SCALE_SPLITS["train"])
    md = [
        "## Analysis: morphology",
        "",
        provenance({"ICWM": cfg.icwm, "MV": cfg.mv}, cfg.eval),
        "",
        f"Link lengths (the protocol trains on {train} and tests the others); success % "
        "[95% CI] pooled over the viewpoints:",
        "",
        md_links,
        "",
        "Flange spacers the controller does not know about (links 100%):",
        "",
        md_spacers,
        "",
        "![success against perturbation size](morphology.png)",
    ]
    return write_outputs(cfg.out_dir, "morphology", "\n".join(md),
                         {"links": csv_links, "spacers": csv_spacers})  # fmt: skip
