"""``icwm analyze emergent``: is in-context identification emergent, or trained?

The MV baseline is given the same probe clips as ICWM at test time. Out of the box it
would not read them: the small backbone skips the context for any variant but ``icwm``
(``SmallICWM._context_for``) and ``ModelPolicy.uses_context`` is False, so the harness
never even probes. ``context_fed_policy`` therefore wraps a shallow copy of the MV model
whose ``variant`` is set to ``icwm``: same weights, but its clip encoder (never trained:
MV never saw a clip) now turns the pool into context tokens that the decoder attends to,
with exactly the ICWM sequence layout. The analysis also measures that the clips really
change the MV model's output (the fraction of queries whose action ids differ from MV
without context), so "it ignored the clips" cannot hide behind the success numbers.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icwm.analysis.common import (
    EvalSettings,
    csv_text,
    eval_config,
    evaluate,
    md_table,
    provenance,
    resolved_settings,
    rig,
    tabletop_config,
    tasks_of,
    view_table,
    write_outputs,
)
from icwm.analysis.psi_states import context_states
from icwm.envs.psi import resolve_azimuths
from icwm.policy.icwm_policy import ModelPolicy

FED_LABEL = "mv+context"


class ContextFedPolicy(ModelPolicy):
    """A ModelPolicy over an MV model that was made to read clips (see module docstring)."""

    def metadata(self) -> dict[str, Any]:
        return {**super().metadata(), "variant": FED_LABEL}


def context_fed_policy(checkpoint: str, n_context: int, seed: int = 0) -> ContextFedPolicy:
    from icwm.policy.loading import load_policy

    base = load_policy(checkpoint, seed=seed)
    if base.variant == "icwm":
        raise ValueError(f"{checkpoint} is an icwm model; emergent needs an mv (or exp) one")
    if base.cfg.backbone != "small":
        raise ValueError(
            f"context feeding is implemented for the small backbone, not {base.cfg.backbone!r}"
        )
    model = copy.copy(base.model)  # shares the weights; only this copy reads context
    model.variant = "icwm"
    return ContextFedPolicy(model, base.tokenizer, n_context=n_context, seed=seed)


@torch.no_grad()
def first_token_probs(model, batch: dict[str, Any]) -> torch.Tensor:
    """[B, V+1] distribution of the first action id (the <act> token's head output)."""
    h = torch.from_numpy(context_states(model, batch, -1, "act"))
    return torch.softmax(model.head(model.decoder.ln_f(h)), -1)


def clips_change_output(checkpoint: str, n_context: int, ev: EvalSettings, n_queries: int = 20):
    """How much the clips move the fed MV's first action id, against plain MV on the same
    queries: (mean total-variation distance of the two distributions, fraction of queries
    whose greedy id changes). Queries: states along a random walk after a probe."""
    from icwm.envs.tabletop import TabletopEnv
    from icwm.policy.icwm_policy import obs_key, to_model_obs
    from icwm.policy.loading import load_policy

    fed, plain = context_fed_policy(checkpoint, n_context), load_policy(checkpoint)
    mode = fed.cfg.obs_mode
    psi = rig(ev, checkpoint)[0]
    env = TabletopEnv(tabletop_config(ev, checkpoint, tasks_of(ev, checkpoint)[0], psi))
    rng = np.random.default_rng(0)
    obs, _ = env.reset(init_state=0)
    pool = fed.probe(env, n_probes=resolved_settings(ev, checkpoint).n_probes, rng=rng)
    queries = []
    for _ in range(n_queries):
        queries.append(obs[obs_key(mode)])
        obs = env.step(rng.uniform(-1, 1, 7).astype(np.float32))[0]
    env.close()
    idx = np.stack(
        [rng.choice(len(pool), n_context, replace=len(pool) < n_context) for _ in range(n_queries)]
    )  # fmt: skip  [Q, N]
    batch = {
        "query_obs": to_model_obs(np.stack(queries), mode),
        "instruction": [env.instruction] * n_queries,
        "context_start": to_model_obs(pool.start_obs[idx], mode),
        "context_actions": torch.from_numpy(pool.actions[idx]),
        "context_end": to_model_obs(pool.end_obs[idx], mode),
        "context_mask": torch.ones(idx.shape, dtype=torch.bool),
    }
    p_fed, p_plain = first_token_probs(fed.model, batch), first_token_probs(plain.model, batch)
    tv = 0.5 * (p_fed - p_plain).abs().sum(-1)
    flips = (p_fed.argmax(-1) != p_plain.argmax(-1)).float()
    return float(tv.mean()), float(flips.mean())


@dataclasses.dataclass(frozen=True)
class EmergentConfig:
    """MV given ICWM's context clips at test time (a layout it never trained on) vs ICWM."""

    mv: str  # MV training run dir
    icwm: str = ""  # ICWM training run dir ("" to leave it out)
    out_dir: str = "runs/analysis"
    n_context: int | None = None  # clips given to MV; None: the ICWM model's N (else 5)
    eval: EvalSettings = EvalSettings()


def emergent(cfg: EmergentConfig) -> Path:
    from icwm.policy.loading import load_policy

    ev, out = cfg.eval, cfg.out_dir
    n = cfg.n_context
    if n is None:
        n = load_policy(cfg.icwm).n_context if cfg.icwm else 5
    fed = context_fed_policy(cfg.mv, n, seed=ev.seed)
    conditions = [
        ("MV (no context)", evaluate(eval_config(ev, cfg.mv, out, "mv"))),
        (f"MV + context (N={n})", evaluate(eval_config(ev, cfg.mv, out, FED_LABEL), policy=fed)),
    ]
    if cfg.icwm:
        conditions.append((f"ICWM (N={n})", evaluate(eval_config(ev, cfg.icwm, out, "icwm",
                                                                 n_context=n))))  # fmt: skip
    tv, flips = clips_change_output(cfg.mv, n, ev)
    header, rows, csv_rows = view_table(conditions, sorted(resolve_azimuths(ev.azimuths)))
    md = [
        "## Analysis: is in-context ability emergent?",
        "",
        provenance({"MV": cfg.mv, "ICWM": cfg.icwm}, ev),
        "",
        f"MV + context: the MV model given {n} probe clips per step, laid out exactly as "
        "ICWM's context (a copy of the model with `variant='icwm'`; its clip encoder was "
        "never trained). Check that the clips reach it, on 20 queries after a probe: the "
        f"distribution of its first action id moves by a total variation of {tv:.3f} from "
        f"plain MV's, and the greedy id changes on {100 * flips:.0f}% of them.",
        "",
        md_table(header, rows),
    ]
    table = csv_text(["condition", "azimuth", "successes", "trials"], csv_rows)
    return write_outputs(out, "emergent", "\n".join(md), {"success": table})
