"""``icwm analyze identifiability``: is Psi(T) a representation of the viewpoint?

For every viewpoint: probe the tabletop (the deployment's probing, ``icwm.envs.probing``)
from a few fixed initial states, draw many N-clip contexts from each pool, and read Psi(T)
at one layer (``icwm.analysis.psi_states``). Then:

1. t-SNE (sklearn, perplexity 30) of the held-out viewpoints' Psi(T), coloured by view;
2. a linear probe for (sin, cos) of the azimuth, fitted on the training viewpoints and
   scored on the held-out ones, next to the same probe fitted on shuffled labels (chance);
3. the silhouette of each held-out viewpoint's cluster in Psi(T).

Outputs: ``analysis_identifiability.md``, ``identifiability_probe.csv``,
``identifiability_tsne.png`` and ``identifiability_states.npz`` (the states, reusable).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from icwm.analysis.angle_probe import (
    CHANCE_ERROR_DEG,
    angular_error_deg,
    fit_angle_probe,
    shuffled_control,
    silhouette_per_view,
)
from icwm.analysis.common import (
    EvalSettings,
    csv_text,
    md_table,
    provenance,
    resolved_settings,
    rig,
    tabletop_config,
    tasks_of,
    write_outputs,
)
from icwm.analysis.psi_states import Pooling, context_states
from icwm.envs.probe_targets import ProbeStrategy
from icwm.envs.psi import resolve_azimuths
from icwm.io import atomic_path, save_figure


@dataclasses.dataclass(frozen=True)
class IdentifiabilityConfig:
    """Psi(T) per viewpoint: t-SNE, linear azimuth probe (seen -> unseen), silhouettes."""

    checkpoint: str  # training run dir of a small-backbone model (icwm, or mv for contrast)
    out_dir: str = "runs/analysis"
    layer: int = -1  # 0: tokens entering block 1; l: output of block l; -1: the last block
    pooling: Pooling = "mean"  # mean | last (context tokens) | act (the <act> query token)
    task: str = ""  # scene the probes run in (and act's instruction); "": the checkpoint's
    fit_azimuths: str = "train"  # viewpoints the probe is fitted on
    test_azimuths: str = "heldout"  # viewpoints it is scored on (and the t-SNE shows)
    pools_per_view: int = 3  # probe pools per viewpoint (from fixed initial states 0..)
    samples_per_pool: int = 20  # N-clip contexts drawn from each pool
    n_context: int | None = None  # clips per context; None: what the model was trained with
    n_probes: int | None = None  # probes per pool; None: the checkpoint's
    allow_overrides: bool = False  # a task / n_probes the checkpoint was not trained with
    strategy: ProbeStrategy = "random"  # probing strategy (icwm.envs.probe_targets)
    perplexity: float = 30.0
    ridge: float = 1.0  # probe regularisation (per sample, on standardised features)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.pools_per_view < 1 or self.samples_per_pool < 1 or (self.n_probes or 1) < 1:
            raise ValueError("pools_per_view, samples_per_pool and n_probes must be >= 1")
        if set(resolve_azimuths(self.fit_azimuths)) & set(resolve_azimuths(self.test_azimuths)):
            raise ValueError("fit_azimuths and test_azimuths overlap: the probe must be "
                             "scored on viewpoints it was not fitted on")  # fmt: skip


def settings(cfg: IdentifiabilityConfig) -> EvalSettings:
    """The shared analysis settings this analysis's fields amount to."""
    return EvalSettings(suite=cfg.task, azimuths=cfg.test_azimuths, n_probes=cfg.n_probes,
                        seed=cfg.seed, allow_overrides=cfg.allow_overrides)  # fmt: skip


def collect_states(cfg: IdentifiabilityConfig, policy, azimuths) -> tuple[np.ndarray, np.ndarray]:
    """-> Psi(T) [V * P * S, d] and the azimuth of each row."""
    from icwm.envs.tabletop import TabletopEnv
    from icwm.policy.icwm_policy import to_model_obs

    mcfg = policy.cfg
    n = mcfg.n_context if cfg.n_context is None else cfg.n_context
    if n < 1:
        raise ValueError("identifiability needs contexts of at least one clip (n_context >= 1)")
    rng = np.random.default_rng(cfg.seed)
    ev, ckpt = settings(cfg), cfg.checkpoint
    views = rig(ev, ckpt, ",".join(f"{a:g}" for a in azimuths))
    n_probes = resolved_settings(ev, ckpt).n_probes
    env = TabletopEnv(tabletop_config(ev, ckpt, tasks_of(ev, ckpt)[0], views[0]))
    states, labels = [], []
    jobs = [(psi, p) for psi in views for p in range(cfg.pools_per_view)]
    for psi, p in tqdm(jobs, desc="identifiability: probe + encode", unit="pool"):
        env.set_camera(psi.camera)
        env.reset(init_state=p)
        pool = policy.probe(env, n_probes=n_probes, strategy=cfg.strategy, rng=rng)
        # S contexts of N distinct clips each (with replacement only if the pool is small).
        idx = np.stack(
            [rng.choice(len(pool), n, replace=len(pool) < n) for _ in range(cfg.samples_per_pool)]
        )  # fmt: skip  [S, N]
        batch = {
            "context_start": to_model_obs(pool.start_obs[idx], mcfg.obs_mode),
            "context_actions": torch.from_numpy(pool.actions[idx]),
            "context_end": to_model_obs(pool.end_obs[idx], mcfg.obs_mode),
            "context_mask": torch.ones(idx.shape, dtype=torch.bool),
        }
        if cfg.pooling == "act":
            query = pool.start_obs[idx[:, 0]]  # the probe's first frames stand in for o_t
            batch["query_obs"] = to_model_obs(query, mcfg.obs_mode)
            batch["instruction"] = [env.instruction] * len(idx)
        states.append(context_states(policy.model, batch, cfg.layer, cfg.pooling))
        labels.append(np.full(len(idx), psi.camera.azimuth_deg))
    env.close()
    return np.concatenate(states), np.concatenate(labels)


def tsne_figure(x: np.ndarray, labels: np.ndarray, perplexity: float, seed: int, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    perp = min(perplexity, (len(x) - 1) / 3.0)  # sklearn needs perplexity < n_samples
    emb = TSNE(2, perplexity=perp, random_state=seed, init="pca").fit_transform(x)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for i, az in enumerate(np.unique(labels)):
        m = labels == az
        ax.scatter(emb[m, 0], emb[m, 1], s=10, color=f"C{i % 10}", label=f"{az:g}°")
    ax.set_title(f"t-SNE of Psi(T) (perplexity {perp:g})")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(title="azimuth", fontsize=8, markerscale=1.5)
    save_figure(fig, path)
    return perp


def probe_report(x_fit, az_fit, x_test, az_test, ridge: float, seed: int) -> dict:
    """Probe errors (fit / per held-out view / pooled), shuffled control, silhouettes."""
    probe = fit_angle_probe(x_fit, az_fit, ridge)
    err_fit = angular_error_deg(probe.predict_deg(x_fit), az_fit)
    err_test = angular_error_deg(probe.predict_deg(x_test), az_test)
    rng = np.random.default_rng(seed)
    return {
        "fit_error": float(err_fit.mean()),
        "test_error": float(err_test.mean()),
        "test_median": float(np.median(err_test)),
        "per_view": {float(a): float(err_test[az_test == a].mean()) for a in np.unique(az_test)},
        "shuffled_error": shuffled_control(x_fit, az_fit, x_test, az_test, ridge, rng),
        "silhouette": silhouette_per_view(x_test, az_test),
    }


def identifiability(cfg: IdentifiabilityConfig) -> Path:
    from icwm.policy.loading import load_policy

    out = Path(cfg.out_dir)
    ev, ckpt = settings(cfg), cfg.checkpoint
    rs = resolved_settings(ev, ckpt)
    policy = load_policy(cfg.checkpoint, seed=cfg.seed)
    fit_az, test_az = resolve_azimuths(cfg.fit_azimuths), resolve_azimuths(cfg.test_azimuths)
    cache = out / "identifiability_states.npz"
    key = repr(dataclasses.replace(cfg, out_dir="", perplexity=0.0, ridge=0.0))
    if cache.exists() and str(np.load(cache)["key"]) == key:  # resume: states are the slow part
        saved = np.load(cache)
        x, az = saved["x"], saved["azimuth"]
    else:
        x, az = collect_states(cfg, policy, tuple(fit_az) + tuple(test_az))
        with atomic_path(cache) as tmp, open(tmp, "wb") as f:  # a file: savez adds no suffix
            np.savez(f, x=x, azimuth=az, key=np.array(key))
    is_fit = np.isin(az, fit_az)
    res = probe_report(x[is_fit], az[is_fit], x[~is_fit], az[~is_fit], cfg.ridge, cfg.seed)
    perp = tsne_figure(x[~is_fit], az[~is_fit], cfg.perplexity, cfg.seed,
                       out / "identifiability_tsne.png")  # fmt: skip

    header = ["held-out azimuth", "probe error (deg)", "silhouette"]
    rows = [[f"{a:g}°", f"{res['per_view'][a]:.1f}", f"{res['silhouette'][a]:.3f}"]
            for a in sorted(res["per_view"])]  # fmt: skip
    mean_sil = float(np.mean(list(res["silhouette"].values())))
    rows.append(["all held-out", f"{res['test_error']:.1f}", f"{mean_sil:.3f}"])
    csv_rows = [[r[0].rstrip("°"), r[1], r[2]] for r in rows]
    n_per_view = cfg.pools_per_view * cfg.samples_per_pool
    md = [
        "## Analysis: identifiability of Psi(T)",
        "",
        provenance({"model": cfg.checkpoint}, settings(cfg), closed_loop=False, extra=
                   f"Psi(T): `{cfg.pooling}` pooling at layer {cfg.layer}; {n_per_view} "
                   f"contexts per viewpoint ({cfg.pools_per_view} probe pools of "
                   f"{rs.n_probes} `{cfg.strategy}` probes in `{tasks_of(ev, ckpt)[0]}`); "
                   "probe fitted "
                   f"on {', '.join(f'{a:g}' for a in fit_az)}, scored on "
                   f"{', '.join(f'{a:g}' for a in test_az)}"),
        "",
        "Linear probe (ridge, standardised Psi(T) -> sin/cos of the azimuth): mean angular "
        f"error {res['fit_error']:.1f}° on the fitting viewpoints, **{res['test_error']:.1f}° "
        f"on held-out viewpoints** (median {res['test_median']:.1f}°); fitted on shuffled "
        f"labels: {res['shuffled_error']:.1f}° (chance is about {CHANCE_ERROR_DEG:.0f}°). "
        "Silhouette: of each held-out viewpoint's samples in Psi(T) (not in the t-SNE "
        "plane), in [-1, 1], higher = better separated.",
        "",
        md_table(header, rows),
        "",
        f"![t-SNE of Psi(T) on held-out viewpoints](identifiability_tsne.png) (perplexity "
        f"{perp:.1f})",
    ]  # fmt: skip
    return write_outputs(out, "identifiability", "\n".join(md),
                         {"probe": csv_text(["azimuth", "probe_error_deg", "silhouette"],
                                            csv_rows)})  # fmt: skip
