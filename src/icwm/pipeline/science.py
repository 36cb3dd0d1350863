"""The multi-seed sections of a pipeline report: per-seed spread, the configurations no
training view had (``EvalStage.shifts``), and the science targets checked against the
measured numbers (never written in advance).

Every rate pools the episodes of all seeds (successes / trials over seeds x views x
episodes) with its 95 % Wilson interval; the per-seed columns show how much one training
run moves, which a single-seed comparison cannot. Every seed and model meets the same
scenes, so the Wilson intervals, which count episodes as independent, are too narrow for
a comparison; the targets' ICWM - MV line carries an interval that resamples the scenes
and the seeds (``icwm.eval.stats.clustered_difference``).
"""

from __future__ import annotations

from pathlib import Path

from icwm.eval.aggregate import paired_difference
from icwm.eval.results import EpisodeRecord, iter_records
from icwm.eval.stats import Rate, rate
from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.layout import GEO_MODEL, Layout, models

GAP_AZIMUTHS = (135.0, 225.0)  # the 120-240 gap: no training view within 45 degrees


def _records(paths: list[Path]) -> list[EpisodeRecord]:
    return list(iter_records([p for p in paths if p.exists()]))


def _rate(records: list[EpisodeRecord], split: str | None = None, azimuths=None) -> Rate:
    chosen = [
        r
        for r in records
        if (split is None or r.split == split)
        and (azimuths is None or round(r.azimuth_deg % 360.0, 6) in azimuths)
    ]
    return rate(sum(bool(r.success) for r in chosen), len(chosen))


def _by_variant(cfg: PipelineConfig, paths_of) -> dict[str, dict[int, list[EpisodeRecord]]]:
    """{model: {seed: records}}: the variants, then icwm_geo where the run has it."""
    out: dict[str, dict[int, list[EpisodeRecord]]] = {}
    for m, seed, name in models(cfg):
        out.setdefault(m, {})[seed] = _records(paths_of(name))
    return out


def _icwm_models(recs: dict) -> list[str]:
    return [m for m in ("icwm", GEO_MODEL) if m in recs]


def _judged(cfg: PipelineConfig, names: list[str]) -> list[str]:
    """``names`` less plain icwm where only its main evaluation ran (``eval.icwm_plain_evals``
    main): its ablations and shifts are icwm_geo's alone."""
    if cfg.eval.icwm_plain_evals == "main" and GEO_MODEL in names:
        return [m for m in names if m != "icwm"]
    return names


def nominal_records(cfg: PipelineConfig, lay: Layout, ablation: str = "none"):
    """{variant: {seed: records}} at the nominal camera (the main evaluation, with the
    held-out azimuths' further scenes where ``eval.heldout_episodes`` adds them)."""
    more = cfg.eval.heldout_episodes and ablation == "none"
    return _by_variant(
        cfg, lambda run: [lay.results(run, ablation), *([lay.more_results(run)] if more else [])]
    )


def shift_records(cfg: PipelineConfig, lay: Layout, axis: str, value: float):
    return _by_variant(cfg, lambda run: [lay.shift_results(run, axis, value)])


def _pooled(per_seed: dict[int, list[EpisodeRecord]]) -> list[EpisodeRecord]:
    return [r for recs in per_seed.values() for r in recs]


def _spread(per_seed: dict[int, list[EpisodeRecord]], **where) -> str:
    rates = [_rate(recs, **where) for recs in per_seed.values() if recs]
    rates = [r for r in rates if r.trials]
    return " / ".join(r.pct(0) for r in rates) or "-"


def seed_table(cfg: PipelineConfig, lay: Layout) -> list[str]:
    """Pooled seen / unseen / gap rates per variant, with the per-seed values."""
    recs = nominal_records(cfg, lay)
    gap = set(GAP_AZIMUTHS)
    seeds = ", ".join(str(s) for s in cfg.train.seeds)
    lines = [
        f"Pooled over the training seeds ({seeds}); per-seed values in seed order.",
        "",
        "| model | seen | unseen | 135 + 225 | unseen per seed |",
        "|---|---|---|---|---|",
    ]
    for v, per_seed in recs.items():
        pooled = _pooled(per_seed)
        lines.append(
            f"| {v} | {_rate(pooled, 'seen').pct_ci()} | {_rate(pooled, 'unseen').pct_ci()} | "
            f"{_rate(pooled, azimuths=gap).pct_ci()} | {_spread(per_seed, split='unseen')} |"
        )
    for ablation in cfg.eval.ablations:
        by_model = nominal_records(cfg, lay, ablation)
        for m in _icwm_models(by_model):
            per_seed = by_model[m]
            pooled = _pooled(per_seed)
            if pooled:
                lines.append(
                    f"| {m} {ablation.replace('_', ' ')} | - | "
                    f"{_rate(pooled, 'unseen').pct_ci()} | {_rate(pooled, azimuths=gap).pct_ci()}"
                    f" | {_spread(per_seed, split='unseen')} |"
                )
    return lines


def shift_table(cfg: PipelineConfig, lay: Layout) -> list[str]:
    """Success at each configuration no training view had, on the shift azimuths."""
    if not cfg.eval.shifts:
        return []
    variants = _judged(cfg, list(dict.fromkeys(m for m, _, _ in models(cfg))))
    diffs = [m for m in ("icwm", GEO_MODEL) if m in variants] if "mv" in variants else []
    offsets = cfg.data.azimuth_offsets or (0.0,) * len(cfg.camera_settings)
    settings = ", ".join(
        f"({e:g} deg, {d:g} m, {f:g} deg" + (f", azimuths {o:+g} deg)" if o else ")")
        for (e, d, f), o in zip(cfg.camera_settings, offsets, strict=True)
    )
    lines = [
        f"At the `{cfg.eval.shift_azimuths}` azimuths, {cfg.eval.shift_episodes} episodes per "
        f"view and seed. Training saw (elevation, distance, field of view): {settings}.",
        "",
        "| camera | " + " | ".join(variants + [f"{m} - mv" for m in diffs]) + " |",
        "|---|" + "---|" * (len(variants) + len(diffs)),
    ]
    for axis, value in cfg.eval.shifts:
        recs = shift_records(cfg, lay, axis, value)
        rates = {v: _rate(_pooled(recs.get(v, {}))) for v in variants}
        cells = [rates[v].pct_ci() for v in variants]
        for m in diffs:
            ok = rates[m].trials and rates["mv"].trials
            cells.append(f"{100 * (rates[m].rate - rates['mv'].rate):+.1f}" if ok else "-")
        lines.append(f"| {axis} = {value:g} | " + " | ".join(cells) + " |")
    return lines


def _verdict(ok: bool) -> str:
    return "met" if ok else "**not met**"


def target_lines(cfg: PipelineConfig, lay: Layout) -> list[str]:
    """The science issue's targets, each with the measured numbers it was judged on: for
    icwm, and for icwm_geo (the same checkpoints read with their clips' geometry) under its
    own heading where the run has it."""
    recs = {v: _pooled(s) for v, s in nominal_records(cfg, lay).items()}
    chosen = _judged(cfg, [m for m in _icwm_models(recs) if recs[m]])
    if "mv" not in recs or not chosen:
        return []
    if chosen == ["icwm"]:
        return _targets_for(cfg, lay, recs, "icwm")
    out = []
    for m in chosen:
        out += [f"{m}:", "", *_targets_for(cfg, lay, recs, m), ""]
    return out[:-1]


def _targets_for(cfg: PipelineConfig, lay: Layout, recs: dict, model: str) -> list[str]:
    icwm_u, mv_u = _rate(recs[model], "unseen"), _rate(recs["mv"], "unseen")
    out = []
    ok = icwm_u.rate >= mv_u.rate + 0.15 and icwm_u.low > mv_u.high
    line = f"- unseen azimuths, ICWM >= MV + 15 with disjoint intervals: {icwm_u.pct_ci()} vs "
    out.append(line + f"{mv_u.pct_ci()}: {_verdict(ok)}")
    d = paired_difference(recs[model], recs["mv"], "unseen")
    if d is not None:
        out.append(
            f"  - ICWM - MV {d.pct_ci()} points (95 % bootstrap over the {d.cells} scenes, "
            "which every seed and model shares, and over the seeds; the Wilson intervals "
            "count the episodes as independent)"
        )
    if "exp" in recs and recs["exp"]:
        exp_u = _rate(recs["exp"], "unseen")
        out.append(
            f"- unseen azimuths, ICWM >= EXP: {icwm_u.pct()} vs {exp_u.pct()}: "
            f"{_verdict(icwm_u.rate >= exp_u.rate)}"
        )
    for axis, value in cfg.eval.shifts:
        s = {v: _pooled(r) for v, r in shift_records(cfg, lay, axis, value).items()}
        if s.get(model) and s.get("mv"):
            a, b = _rate(s[model]), _rate(s["mv"])
            out.append(
                f"- {axis} = {value:g}, ICWM >= MV + 10: {a.pct()} vs {b.pct()}: "
                f"{_verdict(a.rate >= b.rate + 0.10)}"
            )
    g = _rate(recs[model], azimuths=set(GAP_AZIMUTHS))
    out.append(f"- 135 + 225, ICWM > 30 %: {g.pct_ci()}: {_verdict(g.rate > 0.30)}")
    seen = _rate(recs[model], "seen")
    drop = 100 * (seen.rate - icwm_u.rate)
    out.append(
        f"- ICWM seen-to-unseen drop <= 15 points: {seen.pct()} -> {icwm_u.pct()} "
        f"({drop:.1f}): {_verdict(drop <= 15)}"
    )
    abl = {a: _pooled(nominal_records(cfg, lay, a).get(model, {})) for a in cfg.eval.ablations}
    if abl.get("false_context") and abl.get("no_context"):
        f, n = _rate(abl["false_context"], "unseen"), _rate(abl["no_context"], "unseen")
        out.append(
            f"- ablation order false < no context < full (unseen): {f.pct()} < {n.pct()} < "
            f"{icwm_u.pct()}: {_verdict(f.rate < n.rate < icwm_u.rate)}"
        )
    return out


def science_section(cfg: PipelineConfig, lay: Layout) -> list[str]:
    """The report lines for a multi-seed run (or one with camera shifts); [] otherwise."""
    if len(cfg.train.seeds) == 1 and not cfg.eval.shifts:
        return []
    lines = ["### Per model, over seeds", "", *seed_table(cfg, lay), ""]
    shifts = shift_table(cfg, lay)
    if shifts:
        lines += ["### Configurations no training view had", "", *shifts, ""]
    targets = target_lines(cfg, lay)
    if targets:
        lines += ["### Targets (issue 17), judged on the numbers above", "", *targets, ""]
    return lines
