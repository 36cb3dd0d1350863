"""The quickstart's own report section: what the preset ran, what each stage cost, and
a reading of the measured numbers (computed from the results, never written in advance).

It is written as ``analysis_quickstart.md`` next to ``report.md``, which the eval report
appends as a section (``icwm.eval.report``'s ``analysis_*.md`` hook).
"""

from __future__ import annotations

import os
from pathlib import Path

from icwm.eval.aggregate import Condition, Summary
from icwm.eval.stats import Rate
from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.stages import StageTiming, timing_table

EXP_MUST_LEARN = 0.70  # below this on seen views the oracle did not learn: no comparison


def parameter_count(run_dir: Path) -> int | None:
    try:
        from icwm.train.checkpoint import load_model

        model, _, _ = load_model(run_dir)
    except Exception:  # noqa: BLE001 - a missing count must not lose the report
        return None
    return sum(p.numel() for p in model.parameters())


def preset_lines(cfg: PipelineConfig, params: int | None) -> list[str]:
    d, t, e, m = cfg.data, cfg.train, cfg.eval, cfg.train.model
    size = f"{params / 1e6:.2f}M parameters" if params else "parameters unknown"
    if m.obs_mode == "rgb":
        seen = f"as {d.render.image_size} px RGB (third-person camera, no proprio)"
        sm = m.small
        encoder = f"conv {sm.conv_channels} + {sm.spatial_keypoints} spatial-softmax keypoints"
        if t.encoder_pretrain_steps:
            encoder += f" pretrained {t.encoder_pretrain_steps} steps on the rendered keypoints"
            encoder += " (then frozen)" if m.small.freeze_image_encoder else ""
    else:
        seen = "as perfect keypoints (TCP + objects projected into the camera, no proprio)"
        encoder = f"keypoint MLP ({m.small.keypoint_frequencies} Fourier frequencies)"
    return [
        f"- preset `{cfg.preset}`; output `{cfg.out}`",
        f"- tasks `{d.tasks}`: {d.collect.episodes} expert demos per task, replayed and rendered "
        f"from the `{d.render.azimuths}` azimuths {seen}",
        (
            f"- model: small backbone, {encoder}, {m.small.clip_layout} clip tokens, d_model "
            f"{m.small.d_model}, {m.small.n_layer} layers ({size})"
            if m.backbone == "small"
            else f"- model: Qwen2.5-VL ({'tiny, random' if t.qwen_tiny else m.qwen.path}), "
            f"images resized to {m.qwen.image_size or d.render.image_size} px, FAST action tokens "
            f"({size})"
        )
        + f"; icwm reads N={m.n_context} clips of {m.clip_steps} "
        f"steps from `{t.context_source}`"
        + (f" ({d.probe.n_probes} per training view)" if t.context_source == "probes" else "")
        + ("; clip encoder with action x motion products" if m.small.clip_bilinear else "")
        + (
            "; actions predicted in the camera's yaw frame and turned back to the world by "
            "the azimuth each model has (mv and exp: estimated from the frame; icwm: from "
            "its clips; exp_ray: the true one)"
            if m.backbone == "small" and m.small.action_frame == "camera_yaw"
            else ""
        ),
        "- training cameras (elevation deg, distance m, fov deg): "
        + ", ".join(f"({e:g}, {dd:g}, {f:g})" for e, dd, f in cfg.camera_settings)
        + (" (demo i rendered at setting i mod their number)" if d.camera_settings else "")
        + (
            "; each setting's rig turned by "
            + ", ".join(f"{o:+g}" for o in d.azimuth_offsets)
            + " deg from the training azimuths"
            if any(d.azimuth_offsets)
            else ""
        ),
        f"- training: {', '.join(t.variants)} each {t.steps} steps x batch {t.batch_size}, "
        f"lr {t.lr:g}, FAST vocab {cfg.tokenizer.vocab_size}; seeds "
        + ", ".join(str(s) for s in t.seeds)
        + f"; {_threads(t.threads)} (the same command with the same thread count gives the "
        "same numbers; another count sums floats in another order, and the weights drift)",
        *_geometry_lines(cfg),
        f"- evaluation: {e.harness.episodes} episodes per task x viewpoint on "
        f"`{e.harness.azimuths}`; "
        f"{e.harness.n_probes} random probes per episode; ablations "
        f"{', '.join(e.ablations) or 'none'} on `{e.ablation_azimuths}`",
    ]


def _geometry_lines(cfg: PipelineConfig) -> list[str]:
    t = cfg.train
    if not t.tcp_detector_steps:
        return []
    reads = {"azimuth": "azimuth", "view": "azimuth and elevation",
             "camera": "azimuth, elevation and distance"}[cfg.eval.icwm_geo_reads]  # fmt: skip
    clips = {"drawn": "each step's drawn clips",
             "pool": "the episode's whole probe pool"}[cfg.eval.icwm_geo_clips]  # fmt: skip
    zoom = f", zoom augmentation up to {t.tcp_detector_zoom:g}x" if t.tcp_detector_zoom > 1 else ""
    return [
        f"- icwm_geo: every icwm checkpoint evaluated again with the {reads} read off the "
        f"geometry of {clips}, through a TCP detector trained {t.tcp_detector_steps} steps "
        f"on the run's demo and probe frames{zoom} (the rendered TCP point is a training "
        "target only)"
    ]


def _threads(threads: int) -> str:
    if threads:
        return f"{threads} torch thread(s) while training (train.threads)"
    import torch

    return f"torch's default threads while training ({torch.get_num_threads()} here)"


def _rate(summary: Summary, suite: str, model: str, split: str, ablation: str = "none") -> Rate:
    return summary.split(Condition(suite, model, ablation), split).rate


def reading(summary: Summary, suite: str) -> list[str]:
    """Plain statements about the measured rates (95% Wilson intervals decide)."""
    out = []
    models = {c.model for c in summary.conditions if c.suite == suite}
    if "exp" in models:
        r = _rate(summary, suite, "exp", "seen")
        if r.trials and r.rate >= EXP_MUST_LEARN:
            out.append(f"- The oracle EXP learned: {r.pct_ci()} % on seen azimuths.")
        elif r.trials:
            out.append(
                f"- **The oracle EXP reached only {r.pct_ci()} % on seen azimuths (< "
                f"{100 * EXP_MUST_LEARN:.0f} %): it did not learn within this budget, so the "
                "comparison below means little.**"
            )
    if {"exp", "exp_ray"} <= models:
        ray, exp = (_rate(summary, suite, m, "unseen") for m in ("exp_ray", "exp"))
        if ray.trials and exp.trials:
            if ray.low > exp.high:
                side = "above EXP"
            elif ray.high < exp.low:
                side = "below EXP"
            else:
                side = "level with EXP: the 95% intervals overlap"
            out.append(
                f"- The ray-map oracle EXP-ray on unseen azimuths: {ray.pct_ci()} % vs EXP "
                f"{exp.pct_ci()} % ({side})."
            )
    if {"icwm", "mv"} <= models:
        icwm, mv = (_rate(summary, suite, m, "unseen") for m in ("icwm", "mv"))
        if icwm.trials and mv.trials:
            if icwm.low > mv.high:
                verdict = "ICWM beats MV on unseen azimuths (the 95% intervals do not overlap)"
            elif icwm.rate > mv.rate:
                verdict = (
                    "ICWM is above MV on unseen azimuths, but the 95% intervals overlap: "
                    "not a clear win at this number of episodes"
                )
            else:
                verdict = "**ICWM does not beat MV on unseen azimuths**"
            out.append(f"- {verdict}: ICWM {icwm.pct_ci()} % vs MV {mv.pct_ci()} %.")
    full = _rate(summary, suite, "icwm", "unseen")
    for ablation, label in (("false_context", "false context"), ("no_context", "no context")):
        r = _rate(summary, suite, "icwm", "unseen", ablation)
        if r.trials and full.trials:
            side = "below" if r.high < full.low else "not clearly below"
            out.append(
                f"- ICWM with {label} on unseen azimuths: {r.pct_ci()} %, {side} full "
                f"context ({full.pct_ci()} %)."
            )
    return out


def write_section(
    cfg: PipelineConfig,
    summary: Summary,
    timings: list[StageTiming],
    path: Path,
    params: int | None,
    extra: list[str] | None = None,
    elapsed_s: float | None = None,
) -> Path:
    """analysis_quickstart.md; ``extra``: more sections (the multi-seed tables) after the
    reading of the numbers; ``elapsed_s``: the run's wall time, first stage to report."""
    lines = ["## Quickstart run", "", "### What this preset ran", ""]
    lines += preset_lines(cfg, params)
    lines += ["", "### Reading of the numbers", ""]
    for suite in summary.suites():
        lines += reading(summary, suite) or ["- (not enough conditions to compare)"]
    if extra:
        lines += ["", *extra]
    lines += [
        "",
        "### Time per stage",
        "",
        f"On {os.cpu_count()} CPU cores. `CPU s` is user + system time of the process and "
        "its workers; on a shared machine (load average well above the core count) wall "
        "time overstates what the run costs alone, and CPU s / cores is closer to it. "
        "`reused` stages were finished by an earlier run and show that run's times.",
        "",
        timing_table(timings),
    ]
    if elapsed_s is not None:
        jobs = cfg.train.jobs
        beside = (
            f"; with --train.jobs {jobs} the trainings and the TCP detector ran in side "
            "processes beside the main sequence, so the wall column adds up to more"
            if jobs else ""
        )  # fmt: skip
        lines += [
            "",
            f"Elapsed in this invocation, first stage to the report: {elapsed_s:.0f} s "
            f"({elapsed_s / 60:.1f} min){beside}.",
        ]
    from icwm.io import write_text_atomic

    return write_text_atomic(path, "\n".join(lines) + "\n")
