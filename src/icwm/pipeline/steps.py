"""The stages of the cross-view experiment, each a call into another module's Python entry
point (no subprocesses): data collect / render / probe, tokenizer fit, run_training,
run_evaluation, build_report.

``Layout`` (``icwm.pipeline.layout``) says where every stage writes under the output
folder, ``icwm.pipeline.jobs`` builds each stage's job config; ``plan`` turns a
PipelineConfig into the ordered list of (name, hash, work, clear) stages.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from icwm.hashing import hashed_fields
from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.jobs import (
    collect_config,
    encoder_config,
    eval_config,
    probe_config,
    render_config,
    setting_keys,
    tokenizer_config,
    train_config,
)
from icwm.pipeline.layout import GEO_MODEL, GEO_SUFFIX, Layout, eval_stage_name, models, runs
from icwm.pipeline.stages import config_hash
from icwm.train.threads import torch_threads


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    digest: str
    work: Callable[[], Any]
    clear: Callable[[], None]
    # the digest this stage had before its hash stopped naming the run folder (2026-12-24):
    # a marker with it still counts as done, so folders made earlier keep their stages
    legacy_digest: str | None = None
    # May run in a side process beside the main sequence (``icwm.pipeline.schedule``,
    # ``--train.jobs``) as soon as the stages named in ``needs`` are done; its ``work`` and
    # ``clear`` are then picklable (module-level functions under functools.partial).
    side: bool = False
    needs: tuple[str, ...] = ()


def path_free(fields: Any, lay: Layout) -> Any:
    """``fields`` (hashed config fields) with the run folder spelled ``<out>``: a stage's
    hash names what it does, not where its folder is, so the same run under another
    spelling of ``--out`` (relative or absolute) or a moved folder reuses its stages
    instead of clearing them."""
    roots = {str(lay.root), str(lay.root.resolve())}

    def free(value: Any) -> Any:
        if isinstance(value, str):
            for root in roots:
                if value == root or value.startswith(root + "/"):
                    return "<out>" + value[len(root) :]
            return value
        if isinstance(value, dict):
            return {k: free(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [free(v) for v in value]
        return value

    return free(fields)


def _digests(chain: tuple, legacy_chain: tuple, fields: Any, lay: Layout) -> tuple[str, str]:
    """(digest, legacy digest) of a stage whose hashed ``fields`` may name the run folder:
    ``chain`` (the upstream digests) with ``path_free`` fields, and ``legacy_chain`` with
    the fields as they are (the hash before 2026-12-24)."""
    return config_hash(*chain, path_free(fields, lay)), config_hash(*legacy_chain, fields)


def _remove(paths: tuple[Path, ...]) -> None:
    for p in paths:
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _rm(*paths: Path) -> Callable[[], None]:
    """A clear function removing ``paths`` (picklable, so side stages can carry it)."""
    return functools.partial(_remove, paths)


def _clear_views(
    dataset: Path, keys: set[str] | None = None, episodes: slice | None = None
) -> Callable[[], None]:
    """A render stage's outputs: the rendered views of the psi ``keys`` (None: every view);
    the demos and the probe pools stay. Per key, so redoing one camera setting keeps the
    others'. With ``episodes`` (the store-order slice one setting renders) every view of
    those demos goes too: a setting whose camera changed must not leave its old views
    behind, which a split such as ``train`` (matched by azimuth) would still read."""

    def clear() -> None:
        from icwm.data.settings import record_settings
        from icwm.data.store import EpisodeStore

        if not dataset.is_dir():
            return
        store = EpisodeStore(dataset)
        if keys is None:
            record_settings(store, "render", None)  # the next render records its own
            for e in store.episode_ids():
                shutil.rmtree(store.episode_dir(e) / "views", ignore_errors=True)
            return
        # one camera setting of several: the recorded settings (image size, modes) are
        # shared by all of them
        ids = store.episode_ids()
        for e in ids:
            for k in keys:
                shutil.rmtree(store.view_dir(e, k), ignore_errors=True)
        for e in ids[episodes] if episodes is not None else ():
            shutil.rmtree(store.episode_dir(e) / "views", ignore_errors=True)

    return clear


def _clear_pools(dataset: Path, keys: set[str] | None = None) -> Callable[[], None]:
    """A probe stage's outputs: the probe pools of the psi ``keys`` (None: every pool);
    the rendered views stay (a probe stage redone after its render must not undo it)."""

    def clear() -> None:
        from icwm.data.settings import record_settings
        from icwm.data.store import EpisodeStore

        if not dataset.is_dir():
            return
        store = EpisodeStore(dataset)
        if keys is None:
            for strategy in store.probe_strategies():
                record_settings(store, f"probe/{strategy}", None)
            shutil.rmtree(store.root / "probes", ignore_errors=True)
            return
        for strategy in store.probe_strategies():
            for k in keys:
                shutil.rmtree(store.probe_dir(strategy, k), ignore_errors=True)

    return clear


def _eval_hashed(e_cfg) -> dict[str, Any]:
    """The eval stage's hashed fields; the backend as ``backend_key`` (earlier runs' hashes)."""
    from icwm.eval.backend_choice import backend_key

    return {**hashed_fields(e_cfg), "backend": backend_key(e_cfg.backend)}


def evaluate(e_cfg: Any) -> Path:
    """run_evaluation with torch limited to ``threads_per_worker`` threads here too (the
    harness sets it only in its worker processes): the small model's many tiny ops run
    ~30x slower with 2 threads than with 1 on a busy 2-core machine (measured)."""
    from icwm.eval.harness import run_evaluation

    with torch_threads(e_cfg.threads_per_worker):
        return run_evaluation(e_cfg)


def train(t_cfg: Any, threads: int) -> Path:
    """run_training with ``threads`` torch threads (0: leave torch's default)."""
    from icwm.train.commands import run_training

    with torch_threads(threads):
        return run_training(t_cfg)


def plan(cfg: PipelineConfig, lay: Layout) -> list[Stage]:
    """Every stage in order, with hashes chained from the stages it reads."""
    from icwm.data.commands import collect
    from icwm.data.rendering import probe, render
    from icwm.tokenizers.commands import fit

    stages: list[Stage] = []
    if cfg.data.env == "libero":  # expert demos (or official files) -> replayed dataset
        from icwm.pipeline import libero

        h_collect = config_hash("collect", libero.collect_digest_parts(cfg))
        work = lambda: libero.collect_and_replay(cfg, lay.root)  # noqa: E731
        clear = _rm(lay.dataset, lay.tokenizer, libero.hdf5_dir(lay.root))
        stages.append(Stage("collect", h_collect, work, clear))
    else:
        c_cfg = collect_config(cfg, lay)
        h_collect = config_hash("collect", hashed_fields(c_cfg))
        stages.append(
            Stage("collect", h_collect, lambda: collect(c_cfg), _rm(lay.dataset, lay.tokenizer))
        )

    # One render (and probe) stage per training camera setting; with one setting the names
    # are the quickstart's. Each clears only its own views when it has to redo them.
    settings = cfg.camera_settings
    jobs = [("render", render_config, render)]
    if cfg.train.context_source == "probes":
        jobs.append(("probe", probe_config, probe))
    h_data = h_collect
    for name, make_cfg, work in jobs:
        for k in range(len(settings)):
            suffix = "" if len(settings) == 1 else f"_{k}"
            keys = None if len(settings) == 1 else setting_keys(cfg, k)
            own = slice(k, None, len(settings))  # the demos setting k renders
            job_cfg = make_cfg(cfg, lay, k)
            h_data = config_hash(name, h_data, hashed_fields(job_cfg))
            stages.append(
                Stage(
                    f"{name}{suffix}",
                    h_data,
                    lambda w=work, c=job_cfg: w(c),
                    _clear_views(lay.dataset, keys, own)
                    if name == "render"
                    else _clear_pools(lay.dataset, keys),
                )
            )

    h_views = h_data  # what the demo views and probe pools hold
    # The keypoint re-probes come before the encoder, so that with side processes
    # (--train.jobs) the detector, which needs only them, trains while the encoder does.
    h_probes = _tcp_probe_stages(cfg, lay, h_views, stages) if cfg.train.tcp_detector_steps else ""
    f_cfg = tokenizer_config(cfg, lay)
    h_tok = config_hash("tokenizer", h_collect, hashed_fields(f_cfg))
    stages.append(Stage("tokenizer", h_tok, lambda: fit(f_cfg), _rm(lay.tokenizer)))
    if cfg.train.encoder_pretrain_steps:
        from icwm.train.pretrain import pretrain_encoder

        enc_cfg = encoder_config(cfg, lay)
        h_data = config_hash("encoder", h_data, hashed_fields(enc_cfg))
        stages.append(Stage("encoder", h_data, lambda: pretrain_encoder(enc_cfg), _rm(lay.encoder)))

    if cfg.train.qwen_tiny:
        from icwm.models.qwen.tiny import write_tiny_checkpoint

        seed = cfg.train.shared_seed
        h_tok = config_hash("qwen_tiny", h_tok, seed)
        stages.append(
            Stage("qwen_tiny", h_tok, lambda: write_tiny_checkpoint(lay.qwen_tiny, seed=seed),
                  _rm(lay.qwen_tiny))
        )  # fmt: skip

    h_detector = None
    if cfg.train.tcp_detector_steps:
        h_detector = _tcp_detector_stage(cfg, lay, h_probes, stages)

    # Each model is evaluated right after it is trained, so a long run shows its first
    # numbers early; the ablations (of icwm) come after its main evaluation, then the
    # configurations no training view had. A training reads the data, the tokenizer and
    # the encoder (not the detector).
    train_needs = tuple(s.name for s in stages if not s.name.startswith("tcp_"))
    for v, seed, run in runs(cfg):
        t_cfg = train_config(cfg, lay, v, seed)
        chain = ("train", h_data, h_tok)
        h_train, h_train_legacy = _digests(chain, chain, hashed_fields(t_cfg), lay)
        stages.append(
            Stage(
                f"train_{run}",
                h_train,
                functools.partial(train, t_cfg, cfg.train.threads),
                _rm(lay.run_dir(run)),
                h_train_legacy,
                side=True,
                needs=train_needs,
            )
        )
        evals = [("none", None, False)]
        evals += [(a, None, False) for a in cfg.eval.ablations if v == "icwm"]
        evals += [("none", shift, False) for shift in cfg.eval.shifts]
        if v == "icwm" and h_detector:  # icwm_geo: the same checkpoint, after the plain one
            geo = [(a, shift, True) for a, shift, _ in evals]
            evals = (evals if cfg.eval.icwm_plain_evals == "all" else evals[:1]) + geo
        if cfg.eval.heldout_episodes:  # the held-out azimuths' further scenes
            mains = [geo for a, shift, geo in evals if (a, shift) == ("none", None)]
            evals += [("more", None, geo) for geo in mains]
        for ablation, shift, geometry in evals:
            more = ablation == "more"
            ablation = "none" if more else ablation
            e_cfg = eval_config(cfg, lay, v, ablation, run, shift, geometry, more)
            results = Path(e_cfg.out)
            name = eval_stage_name(run + GEO_SUFFIX if geometry else run, v, ablation, shift)
            name = "more_" + name.removeprefix("eval_") if more else name
            detector = (h_detector,) if geometry else ()
            digest, legacy = _digests(
                ("eval", h_train, *detector), ("eval", h_train_legacy, *detector),
                _eval_hashed(e_cfg), lay,
            )  # fmt: skip
            stages.append(
                Stage(
                    name,
                    digest,
                    lambda e_cfg=e_cfg: evaluate(e_cfg),
                    _rm(results, results.parent / "gifs" / f"{e_cfg.label}_{ablation}_random"),
                    legacy,
                    needs=(f"train_{run}", *(("tcp_detector",) if geometry else ())),
                )
            )
    return stages


def _tcp_probe_stages(cfg: PipelineConfig, lay: Layout, h_views: str, stages: list) -> str:
    """Append the keypoint re-probe of every probe stage; returns the last one's digest."""
    from icwm.data.rendering import probe

    settings = cfg.camera_settings
    h = h_views
    for k in range(len(settings)):
        suffix = "" if len(settings) == 1 else f"_{k}"
        keys = None if len(settings) == 1 else setting_keys(cfg, k)
        job = dataclasses.replace(
            probe_config(cfg, lay, k), path=str(lay.tcp_probes), modes="both",
            scene_from=str(lay.dataset),
        )  # fmt: skip
        h = config_hash("tcp_probes", h, hashed_fields(job))

        def work(job=job) -> None:
            side_dataset(lay.dataset, lay.tcp_probes)
            probe(job)

        stages.append(Stage(f"tcp_probes{suffix}", h, work, _clear_pools(lay.tcp_probes, keys)))
    return h


def _tcp_detector_stage(cfg: PipelineConfig, lay: Layout, h_probes: str, stages: list) -> str:
    """Append the TCP detector's training (a side stage); returns its digest."""
    from icwm.train.tcp_detector import TcpDetectorConfig, train_tcp_detector

    d_cfg = TcpDetectorConfig(
        dataset=str(lay.dataset), out=str(lay.tcp_detector), probe_datasets=(str(lay.tcp_probes),),
        image_size=cfg.data.render.image_size, steps=cfg.train.tcp_detector_steps,
        threads=cfg.train.threads, seed=cfg.train.shared_seed, zoom=cfg.train.tcp_detector_zoom,
    )  # fmt: skip
    h = config_hash("tcp_detector", h_probes, hashed_fields(d_cfg))
    probes = tuple(s.name for s in stages if s.name.startswith("tcp_probes"))
    work = functools.partial(train_tcp_detector, d_cfg)
    stages.append(Stage("tcp_detector", h, work, _rm(lay.tcp_detector), side=True, needs=probes))
    return h


def side_dataset(dataset: Path, side: Path) -> None:
    """Make ``side`` a dataset with ``dataset``'s collect and render settings and no probe
    pools, so pools recorded there match the dataset's scenes (a no-op once it exists)."""
    from icwm.data.store import MANIFEST
    from icwm.io import write_json_atomic

    if (side / MANIFEST).is_file():
        return
    manifest = json.loads((dataset / MANIFEST).read_text())
    manifest["settings"] = {
        k: v for k, v in manifest.get("settings", {}).items() if not k.startswith("probe/")
    }
    side.mkdir(parents=True, exist_ok=True)
    write_json_atomic(side / MANIFEST, manifest)


def result_files(cfg: PipelineConfig, lay: Layout) -> list[Path]:
    """The results files the report reads (nominal camera), main runs first."""
    files = [lay.results(name) for _, _, name in models(cfg)]
    if cfg.eval.heldout_episodes:
        files += [lay.more_results(name) for _, _, name in models(cfg)]
    return files + [
        lay.results(name, a)
        for m, _, name in models(cfg)
        if m in ("icwm", GEO_MODEL)
        for a in cfg.eval.ablations
    ]
