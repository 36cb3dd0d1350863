"""``icwm run --preset NAME --dry-run``: every stage of a pipeline with its inputs, outputs,
amount of work and estimated wall time on this machine (2 CPU cores) and on one GPU.
Nothing runs, nothing is imported beyond the configs, nothing is written.

The estimates are a cost model, not measurements of this run: per-unit costs measured
on this project's 2-core CPU when idle (``benchmarks/bench_libero.py``, the quickstart's
stage times; see ``UNIT_COSTS``) and assumed GPU figures (rendering on the GPU through
EGL, bf16 training). They say which stage dominates and whether a run fits a machine,
to within a factor of ~2; a busy machine is slower.
"""

from __future__ import annotations

import dataclasses
import os

from icwm.envs.psi import resolve_azimuths
from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.layout import GEO_SUFFIX, eval_stage_name, runs

# Seconds per unit: (this CPU, one GPU). Render: one frame at <= 256 px; physics: one
# control step; reset: one episode reset with its settle steps; build: one scene.
UNIT_COSTS: dict[str, dict[str, tuple[float, float]]] = {
    "libero": {
        "render": (0.09, 0.002),  # llvmpipe ~90-100 ms/frame (bench_libero, idle)
        # <= 128 px: multisampling off (LiberoConfig.multisample), 39-49 ms (bench_libero;
        # libero-cpu's render stage: 1031 CPU s for 21216 frames)
        "render_small": (0.05, 0.002),
        "physics": (0.010, 0.004),  # GPU machines have faster cores; physics stays on CPU
        "reset": (1.0, 0.4),
        "build": (20.0, 10.0),
    },
    "tabletop": {
        "render": (0.003, 0.001),
        "physics": (0.002, 0.001),
        "reset": (0.05, 0.03),
        "build": (0.5, 0.3),
    },
}
# Training: seconds per sample (forward + backward) for the small backbone at d_model 64,
# 2 layers (~15k tokens/s on the 2 cores, MISSION.md), scaled by d_model^2 x layers; the
# 3B Qwen2.5-VL: ~4.5e13 FLOP per sample of 11 images at 224 px, at ~160 TFLOP/s on an
# H100 (bf16, 40% utilisation); a CPU cannot train it (~1e11 FLOP/s: hours per sample).
SMALL_SAMPLE_S = (1.5e-3, 5e-5)
QWEN_SAMPLE_S = (450.0, 0.28)
QWEN_INFER_S = (30.0, 0.185)  # per replanning step with N=5 clips (paper: 0.185 s, 4090)
SMALL_INFER_S = (0.01, 0.003)
# Typical demo length (steps) and a failed evaluation episode's length (the step limit).
LIBERO_DEMO_STEPS = {"libero_spatial": 110, "libero_object": 135, "libero_goal": 110,
                     "libero_10": 280}  # fmt: skip
LIBERO_LIMIT = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
ALIASES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal",
           "long": "libero_10", "libero_long": "libero_10"}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class StagePlan:
    name: str
    inputs: str
    outputs: str
    work: str
    cpu_s: float
    gpu_s: float


def _tasks(cfg: PipelineConfig) -> list[tuple[str, int, int]]:
    """[(task or suite, demo steps, step limit)] with one entry per task (no imports)."""
    out = []
    for tok in (t.strip() for t in cfg.data.tasks.split(",") if t.strip()):
        if cfg.data.env == "libero":
            suite = ALIASES.get(tok.split(":")[0], tok.split(":")[0])
            n = 1 if ":" in tok else 10
            demo, limit = LIBERO_DEMO_STEPS.get(suite, 150), LIBERO_LIMIT.get(suite, 300)
            out += [(tok, demo, limit)] * n
        else:
            from icwm.envs.tasks import resolve_tasks

            out += [(t, 25, 60) for t in resolve_tasks(tok)]
    return out


def _train_sample_s(cfg: PipelineConfig) -> tuple[float, float]:
    m = cfg.train.model
    if m.backbone == "qwen":
        return QWEN_SAMPLE_S
    scale = (m.small.d_model / 64) ** 2 * m.small.n_layer / 2
    return SMALL_SAMPLE_S[0] * scale, SMALL_SAMPLE_S[1] * scale


def plan_costs(cfg: PipelineConfig) -> list[StagePlan]:
    """The stages ``icwm.pipeline.steps.plan`` would run, in its order, with costs."""
    d, t, e = cfg.data, cfg.train, cfg.eval
    u = UNIT_COSTS["libero" if d.env == "libero" else "tabletop"]
    if "render_small" in u and d.render.image_size <= 128:
        u = {**u, "render": u["render_small"]}
    tasks = _tasks(cfg)
    n_tasks, views = len(tasks), len(resolve_azimuths(d.render.azimuths))
    demos = n_tasks * d.collect.episodes
    demo_steps = sum(s for _, s, _ in tasks) * d.collect.episodes
    both = lambda k, n: (u[k][0] * n, u[k][1] * n)  # noqa: E731
    plans = []

    def add(name, inputs, outputs, work, *costs):
        plans.append(StagePlan(name, inputs, outputs, work, sum(c[0] for c in costs),
                               sum(c[1] for c in costs)))  # fmt: skip

    root = cfg.out
    if d.env == "libero" and d.libero_hdf5:
        add("collect", f"official demos {d.libero_hdf5}", f"{root}/dataset (states)",
            f"replay <= {demos} demos ({demo_steps} steps)", both("build", n_tasks),
            both("physics", demo_steps), both("reset", demos))  # fmt: skip
    else:
        src = "LIBERO scripted experts" if d.env == "libero" else "tabletop scripted experts"
        out = f"{root}/dataset" + (" (+ libero_hdf5/)" if d.env == "libero" else "")
        add("collect", f"{src}, {d.tasks}", out, f"{demos} demos (~{demo_steps} steps)",
            both("build", n_tasks), both("physics", 2 * demo_steps),
            both("reset", 2 * demos))  # fmt: skip
    # one render and one probe stage per training camera setting (the demos split
    # between the settings), named as icwm.pipeline.steps.plan names them
    settings = cfg.camera_settings
    suffixes = [""] if len(settings) == 1 else [f"_{k}" for k in range(len(settings))]
    frames = demo_steps * views // len(settings)
    for k, ((el, dist, fov), sfx) in enumerate(zip(settings, suffixes, strict=True)):
        add(f"render{sfx}", f"{root}/dataset states", f"views/ x {views} azimuths "
            f"({cfg.setting_azimuth_spec(k)}) at ({el:g} deg, {dist:g} m, {fov:g} deg), "
            f"{d.render.image_size} px",
            f"{frames} frames", both("render", frames), both("build", n_tasks))  # fmt: skip

    def add_probes(name: str, inputs: str, outputs: str) -> None:  # one per camera setting
        scenes = -(-d.probe.n_probes // d.probe.probes_per_scene)
        renders = 2 * d.probe.n_probes * views
        for sfx in suffixes:
            add(f"{name}{sfx}", inputs, outputs, f"{scenes} scenes, {renders} frames",
                both("render", renders), both("reset", scenes),
                both("physics", d.probe.n_probes * t.model.clip_steps))  # fmt: skip

    if t.context_source == "probes":
        add_probes("probe", "the dataset's first task",
                   f"probes/random x {views} pools of {d.probe.n_probes} clips")  # fmt: skip
    if t.tcp_detector_steps:  # the pools again with keypoints (before the encoder)
        add_probes("tcp_probes", "the probe stage's seeds",
                   f"{root}/tcp_probes x {views} pools with keypoints")  # fmt: skip
    add("tokenizer", "demo actions", f"{root}/tokenizer ({cfg.tokenizer.kind}, vocab "
        f"{cfg.tokenizer.vocab_size})", f"{demo_steps} actions", (10.0, 10.0))  # fmt: skip
    if t.encoder_pretrain_steps:
        n = t.encoder_pretrain_steps * 128
        add("encoder", "rendered keypoints", f"{root}/encoder", f"{t.encoder_pretrain_steps}"
            " steps", (n * 5e-4, n * 2e-5))  # fmt: skip
    if t.qwen_tiny:
        add("qwen_tiny", "icwm.models.qwen.tiny", f"{root}/qwen-tiny", "a random tiny "
            "Qwen2.5-VL", (5.0, 5.0))  # fmt: skip
    if t.tcp_detector_steps:  # then the TCP detector, trained on them
        n = t.tcp_detector_steps * 64
        add("tcp_detector", "demo frames + tcp_probes", f"{root}/tcp_detector",
            f"{t.tcp_detector_steps} steps", (n * 2e-3, n * 4e-5))  # fmt: skip
    per_sample = _train_sample_s(cfg)
    infer = QWEN_INFER_S if t.model.backbone == "qwen" else SMALL_INFER_S
    eval_views = len(resolve_azimuths(e.harness.azimuths))
    abl_views = len(resolve_azimuths(e.ablation_azimuths))
    # a failed episode runs to its task's limit: the step counts are upper bounds
    limits = [e.harness.max_steps or lim for _, _, lim in tasks]
    chunk = e.harness.execute_steps or t.model.chunk
    shift_views = len(resolve_azimuths(e.shift_azimuths))
    for v, _, run in runs(cfg):
        n = t.steps * t.batch_size
        add(f"train_{run}", "dataset, tokenizer" + (", probe pools" if v == "icwm" else ""),
            f"{root}/checkpoints/{run}", f"{t.steps} steps x batch {t.batch_size} "
            f"({t.model.backbone})", (n * per_sample[0], n * per_sample[1]))  # fmt: skip
        labels = [run] + ([run + GEO_SUFFIX] if v == "icwm" and t.tcp_detector_steps else [])
        evals = []
        for label in labels:  # icwm_geo's after the plain icwm's, as plan() orders them
            evals += [("none", None, eval_views, e.harness.episodes, label)]
            if len(labels) > 1 and label == run and e.icwm_plain_evals == "main":
                continue  # plain icwm: the main evaluation only
            evals += [(a, None, abl_views, e.harness.episodes, label) for a in e.ablations
                      if v == "icwm"]  # fmt: skip
            evals += [("none", s, shift_views, e.shift_episodes, label) for s in e.shifts]
        if e.heldout_episodes:  # the held-out azimuths' further scenes, as plan() adds them
            more = e.heldout_episodes - e.harness.episodes
            held = len(resolve_azimuths("heldout"))
            evals += [("more", None, held, more, label) for label in labels]
        for ablation, shift, nv, n_eps, label in evals:
            eps, per_task = n_tasks * nv * n_eps, nv * n_eps
            probing = v == "icwm" and ablation != "no_context"
            probe_steps = e.harness.n_probes * t.model.clip_steps if probing else 0
            steps = per_task * sum(lim + probe_steps for lim in limits)
            replans = per_task * sum(-(-lim // chunk) for lim in limits)
            renders = replans + eps * (2 * e.harness.n_probes if probing else 0)
            if ablation == "more":
                name, out = f"more_{label}", f"results/more/{label}.jsonl"
            else:
                name = eval_stage_name(label, v, ablation, shift)
                out = f"results/{name.removeprefix('eval_')}.jsonl"
            add(name, f"checkpoints/{run}", out,
                f"{eps} episodes ({n_tasks} tasks x {nv} views x {n_eps}), <= {steps} "
                f"steps, {renders} frames", both("physics", steps), both("render", renders),
                both("reset", 2 * eps), (replans * infer[0], replans * infer[1]))  # fmt: skip
    add("report", "results/*.jsonl", f"{root}/report.md", "tables with intervals", (5.0, 5.0))
    workers = max(1, d.render.workers or 2)
    parallel = ("render", "probe", "tcp_probes", "eval", "ablation", "shift", "more")
    return [dataclasses.replace(p, cpu_s=p.cpu_s / workers if p.name.startswith(parallel)
                                else p.cpu_s) for p in plans]  # fmt: skip


def _fmt(s: float) -> str:
    if s >= 86400 * 2:
        return f"{s / 86400:.0f} d"
    if s >= 3600:
        return f"{s / 3600:.1f} h"
    return f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


def print_dry_run(cfg: PipelineConfig) -> list[StagePlan]:
    """Print the plan table and the totals; returns the plans."""
    plans = plan_costs(cfg)
    print(f"icwm run --dry-run ({cfg.preset}): {len(plans)} stages into {cfg.out}; nothing runs")
    print(f"env {cfg.data.env}, tasks {cfg.data.tasks}, backbone {cfg.train.model.backbone}")
    for i, p in enumerate(plans, 1):
        print(f"\n{i:2d}. {p.name}\n    in:   {p.inputs}\n    out:  {p.outputs}\n"
              f"    work: {p.work}\n    cost: {_fmt(p.cpu_s)} here (2 CPU cores), "
              f"{_fmt(p.gpu_s)} on one GPU")  # fmt: skip
    cpu, gpu = sum(p.cpu_s for p in plans), sum(p.gpu_s for p in plans)
    print(
        f"\ntotal: {_fmt(cpu)} here, {_fmt(gpu)} on one GPU (cost model: "
        "icwm.pipeline.dryrun.UNIT_COSTS; a busy machine is slower)"
    )
    jobs = cfg.train.jobs
    if jobs:  # the side stages share the cores among themselves, the rest as above
        side = sum(p.cpu_s for p in plans if p.name.startswith(("train_", "tcp_detector")))
        lanes = min(jobs, os.cpu_count() or 1)
        print(
            f"with --train.jobs {jobs}: the trainings and the detector in side processes, "
            f"about {_fmt(cpu - side + side / lanes)} here"
        )
    return plans
