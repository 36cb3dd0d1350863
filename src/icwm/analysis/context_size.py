"""``icwm analyze context-size``: success and latency for N = 0, 1, 3, 5, 8 clips.

Success: one condition ``icwm@N<k>`` per N on the held-out viewpoints (the model is the
same; only the number of clips drawn from the pool per step changes; N=0 gives the model
an empty context). Latency: ms per ``predict_action`` (query encoding + greedy decoding of
one chunk, the pool encoded once as in deployment), median over ``latency_steps`` calls
in this process after a warm-up, on one probed scene; MV's, if given, as the reference.
The cores are shared, so latencies carry the machine's load: compare rows of one run.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from pathlib import Path

import numpy as np

from icwm.analysis.common import (
    EvalSettings,
    csv_text,
    eval_config,
    evaluate,
    md_table,
    provenance,
    resolved_settings,
    rig,
    success,
    tabletop_config,
    tasks_of,
    write_outputs,
)
from icwm.io import save_figure


@dataclasses.dataclass(frozen=True)
class ContextSizeConfig:
    """ICWM success and ms/step for several context sizes N on the held-out viewpoints."""

    icwm: str  # ICWM training run dir
    mv: str = ""  # MV run dir for the latency / success reference ("" to leave it out)
    out_dir: str = "runs/analysis"
    sizes: tuple[int, ...] = (0, 1, 3, 5, 8)
    latency_steps: int = 20
    latency_threads: int = 1  # torch threads while timing (fewer = less noise on shared cores)
    eval: EvalSettings = EvalSettings()

    def __post_init__(self) -> None:
        if not self.sizes or min(self.sizes) < 0 or self.latency_steps < 1:
            raise ValueError("sizes must be non-empty and >= 0, latency_steps >= 1")


def step_latency_ms(
    policy, ev: EvalSettings, steps: int, warmup: int = 3, threads: int = 1, checkpoint: str = ""
) -> float:
    """Median ms per predict_action on one probed scene (first task, first azimuth) under
    ``checkpoint``'s conditions."""
    import torch

    from icwm.envs.tabletop import TabletopEnv

    psi = rig(ev, checkpoint)[0]
    env = TabletopEnv(tabletop_config(ev, checkpoint, tasks_of(ev, checkpoint)[0], psi))
    obs, _ = env.reset(init_state=0)
    rng = np.random.default_rng(0)
    if policy.uses_context:
        n_probes = resolved_settings(ev, checkpoint).n_probes
        policy.set_context(policy.probe(env, n_probes=n_probes, rng=rng))
    times, before = [], torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for i in range(warmup + steps):
            t0 = time.perf_counter()
            policy.predict_action(obs, env.instruction)
            if i >= warmup:
                times.append(1000 * (time.perf_counter() - t0))
    finally:
        torch.set_num_threads(before)
        env.close()
    return statistics.median(times)


def _figure(sizes, rates, latencies, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    ax.plot(sizes, [100 * r for r in rates], "o-", color="C0")
    ax.set_xlabel("clips in context N")
    ax.set_ylabel("success % (held-out views)", color="C0")
    ax.set_ylim(0, 100)
    twin = ax.twinx()
    twin.plot(sizes, latencies, "s--", color="C1")
    twin.set_ylabel("ms / step", color="C1")
    save_figure(fig, path)


def context_size(cfg: ContextSizeConfig) -> Path:
    from icwm.policy.loading import load_policy

    ev, out = cfg.eval, Path(cfg.out_dir)
    rows, csv_rows, rates, latencies = [], [], [], []
    if cfg.mv:
        recs = evaluate(eval_config(ev, cfg.mv, out, "mv"))
        ms = step_latency_ms(load_policy(cfg.mv), ev, cfg.latency_steps,
                             threads=cfg.latency_threads, checkpoint=cfg.mv)  # fmt: skip
        r = success(recs)
        rows.append(["MV", "-", r.pct_ci(), f"{ms:.1f}", "1.00"])
        csv_rows.append(["mv", 0, r.successes, r.trials, f"{ms:.3f}"])
        mv_ms = ms
    for n in cfg.sizes:
        recs = evaluate(eval_config(ev, cfg.icwm, out, f"icwm@N{n}", n_context=n))
        policy = load_policy(cfg.icwm, n_context=n)
        ms = step_latency_ms(policy, ev, cfg.latency_steps, threads=cfg.latency_threads,
                             checkpoint=cfg.icwm)  # fmt: skip
        r = success(recs)
        ratio = f"{ms / mv_ms:.2f}" if cfg.mv else "-"
        rows.append([f"ICWM N={n}", str(n), r.pct_ci(), f"{ms:.1f}", ratio])
        csv_rows.append(["icwm", n, r.successes, r.trials, f"{ms:.3f}"])
        rates.append(r.rate)
        latencies.append(ms)
    _figure(list(cfg.sizes), rates, latencies, out / "context_size.png")
    md = [
        "## Analysis: context size",
        "",
        provenance({"ICWM": cfg.icwm, "MV": cfg.mv}, ev,
                   f"latency: median of {cfg.latency_steps} steps in one process, "
                   f"{cfg.latency_threads} torch thread(s), {os.cpu_count()} cores shared "
                   f"(load average {os.getloadavg()[0]:.1f} at the end), pool encoded once"),
        "",
        md_table(["condition", "N", "success % [95% CI]", "ms / step", "x MV"], rows),
        "",
        "ms / step decodes until the end id, so rows also differ by how many ids the model "
        "emits per chunk; `icwm bench latency` times fixed-length decoding.",
        "",
        "![success and latency against N](context_size.png)",
    ]  # fmt: skip
    table = csv_text(["model", "n_context", "successes", "trials", "ms_per_step"], csv_rows)
    return write_outputs(out, "context_size", "\n".join(md), {"table": table})
