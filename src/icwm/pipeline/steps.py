"""The stages of the cross-view experiment, each a call into another module's Python entry
point (no subprocesses): data collect / render / probe, tokenizer fit, run_training,
run_evaluation, build_report.

``Layout`` says where every stage writes under the output folder; ``plan`` turns a
PipelineConfig into the ordered list of (name, hash, work, clear) stages.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.stages import config_hash


@dataclasses.dataclass(frozen=True)
class Layout:
    """Paths under the output folder."""

    root: Path

    @property
    def dataset(self) -> Path:
        return self.root / "dataset"

    @property
    def tokenizer(self) -> Path:
        return self.root / "tokenizer"

    @property
    def encoder(self) -> Path:
        return self.root / "encoder"

    @property
    def qwen_tiny(self) -> Path:
        return self.root / "qwen-tiny"

    def run_dir(self, variant: str) -> Path:
        return self.root / "checkpoints" / variant

    def results(self, variant: str, ablation: str = "none") -> Path:
        name = variant if ablation == "none" else f"{variant}_{ablation}"
        return self.root / "results" / f"{name}.jsonl"


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    digest: str
    work: Callable[[], Any]
    clear: Callable[[], None]


def _rm(*paths: Path) -> Callable[[], None]:
    def clear() -> None:
        for p in paths:
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()

    return clear


def _clear_views(dataset: Path) -> Callable[[], None]:
    """Drop every rendered view and probe pool (the demos stay)."""

    def clear() -> None:
        from icwm.data.store import EpisodeStore

        if not dataset.is_dir():
            return
        store = EpisodeStore(dataset)
        for e in store.episode_ids():
            shutil.rmtree(store.episode_dir(e) / "views", ignore_errors=True)
        shutil.rmtree(store.root / "probes", ignore_errors=True)

    return clear


def collect_config(cfg: PipelineConfig, lay: Layout):
    from icwm.data.commands import CollectConfig

    d = cfg.data
    return CollectConfig(
        out=str(lay.dataset), tasks=d.tasks, episodes=d.episodes,
        start_spread_m=d.start_spread_m, layout=d.layout,
    )  # fmt: skip


def render_config(cfg: PipelineConfig, lay: Layout):
    from icwm.data.rendering import RenderConfig

    return RenderConfig(
        path=str(lay.dataset),
        azimuths=cfg.data.azimuths,
        image_size=cfg.data.image_size,
        distance=cfg.data.camera_distance,
        fovy_deg=cfg.data.fovy_deg,
        modes="both" if cfg.train.encoder_pretrain_steps else cfg.train.model.obs_mode,
        workers=cfg.data.workers,
    )


def encoder_config(cfg: PipelineConfig, lay: Layout):
    from icwm.models.pretrain import EncoderPretrainConfig

    m = cfg.train.model
    return EncoderPretrainConfig(
        dataset=str(lay.dataset), out=str(lay.encoder), views=cfg.data.azimuths,
        conv_channels=m.conv_channels, spatial_keypoints=m.spatial_keypoints,
        image_size=cfg.data.image_size, steps=cfg.train.encoder_pretrain_steps,
        seed=cfg.train.seed,
    )  # fmt: skip


def probe_config(cfg: PipelineConfig, lay: Layout):
    from icwm.data.rendering import ProbeConfig

    return ProbeConfig(
        path=str(lay.dataset),
        azimuths=cfg.data.azimuths,
        n_probes=cfg.data.train_probes,
        probes_per_scene=cfg.data.train_probes_per_scene,
        clip_steps=cfg.train.model.clip_steps,
        image_size=cfg.data.image_size,
        distance=cfg.data.camera_distance,
        fovy_deg=cfg.data.fovy_deg,
        modes=cfg.train.model.obs_mode,
        workers=cfg.data.workers,
    )


def tokenizer_config(cfg: PipelineConfig, lay: Layout):
    from icwm.tokenizers.commands import FitConfig

    t = cfg.tokenizer
    return FitConfig(
        out=lay.tokenizer, dataset=lay.dataset, kind=t.kind, vocab_size=t.vocab_size,
        scale=t.scale, chunk=cfg.train.model.chunk, normalize=t.normalize,
    )  # fmt: skip


def train_config(cfg: PipelineConfig, lay: Layout, variant: str):
    from icwm.data.dataset import DatasetConfig
    from icwm.train.config import TrainConfig

    t = cfg.train
    data = DatasetConfig(
        path=str(lay.dataset), views=cfg.data.azimuths, obs_mode=t.model.obs_mode,
        context_source=t.context_source, in_memory=True, seed=t.seed,
    )  # fmt: skip
    model = cfg.model_for(variant)
    if t.qwen_tiny:
        model = dataclasses.replace(model, qwen_path=str(lay.qwen_tiny))
    return TrainConfig(
        model=model, data=data, tokenizer=str(lay.tokenizer),
        out=str(lay.run_dir(variant)), steps=t.steps, batch_size=t.batch_size, lr=t.lr,
        warmup_steps=t.warmup_steps, seed=t.seed, mixed_precision=t.mixed_precision,
        context_pool_per_view=t.context_pool_per_view if variant == "icwm" else 0,
        encoder_init=str(lay.encoder) if t.encoder_pretrain_steps else "",
        num_workers=t.num_workers, ckpt_every=min(t.ckpt_every, t.steps),
        log_every=max(1, min(10, t.steps)), resume=True,
    ).aligned()  # fmt: skip


EVAL_BACKENDS = {
    "box": "icwm.eval.backend:TabletopBackend",
    "disc": "icwm.eval.backend:TabletopDiscBackend",
}


def eval_config(cfg: PipelineConfig, lay: Layout, variant: str, ablation: str = "none"):
    from icwm.eval.config import EvalConfig

    e = cfg.eval
    return EvalConfig(
        checkpoint=str(lay.run_dir(variant)), suite=cfg.data.tasks,
        azimuths=e.azimuths if ablation == "none" else e.ablation_azimuths,
        episodes=e.episodes, seed=e.seed, max_steps=e.max_steps, ablation=ablation,
        execute_steps=e.execute_steps, camera_distance=cfg.data.camera_distance,
        fovy_deg=cfg.data.fovy_deg,
        n_probes=e.n_probes, label=variant, out=str(lay.results(variant, ablation)),
        workers=e.workers, threads_per_worker=1, gif_episodes=e.gif_episodes,
        backend=EVAL_BACKENDS[cfg.data.layout],
    )  # fmt: skip


@contextlib.contextmanager
def torch_threads(n: int):
    """Run a block with ``n`` torch threads (0: leave torch's default), then restore."""
    import torch

    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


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


def _hashed(c: Any, *drop: str) -> dict[str, Any]:
    """A sub-config as a dict without the fields that do not change its result."""
    d = dataclasses.asdict(c)
    for k in drop:
        d.pop(k, None)
    return d


# Fields of the sub-configs that change speed or location, not results.
_SPEED = ("workers", "num_workers", "out", "path", "dataset", "checkpoint", "tokenizer")
_SPEED_TRAIN = (*_SPEED, "ckpt_every", "log_every", "resume", "encoder_init")
_SPEED_EVAL = (*_SPEED, "gif_episodes", "threads_per_worker")


def plan(cfg: PipelineConfig, lay: Layout) -> list[Stage]:
    """Every stage in order, with hashes chained from the stages it reads."""
    from icwm.data.commands import collect
    from icwm.data.rendering import probe, render
    from icwm.tokenizers.commands import fit

    stages: list[Stage] = []
    c_cfg = collect_config(cfg, lay)
    h_collect = config_hash("collect", _hashed(c_cfg, *_SPEED))
    stages.append(
        Stage("collect", h_collect, lambda: collect(c_cfg), _rm(lay.dataset, lay.tokenizer))
    )

    r_cfg = render_config(cfg, lay)
    h_data = config_hash("render", h_collect, _hashed(r_cfg, *_SPEED))
    stages.append(Stage("render", h_data, lambda: render(r_cfg), _clear_views(lay.dataset)))
    if cfg.train.context_source == "probes":
        p_cfg = probe_config(cfg, lay)
        h_data = config_hash("probe", h_data, _hashed(p_cfg, *_SPEED))
        stages.append(Stage("probe", h_data, lambda: probe(p_cfg), _clear_views(lay.dataset)))

    f_cfg = tokenizer_config(cfg, lay)
    h_tok = config_hash("tokenizer", h_collect, _hashed(f_cfg, *_SPEED))
    stages.append(Stage("tokenizer", h_tok, lambda: fit(f_cfg), _rm(lay.tokenizer)))
    if cfg.train.encoder_pretrain_steps:
        from icwm.models.pretrain import pretrain_encoder

        enc_cfg = encoder_config(cfg, lay)
        h_data = config_hash("encoder", h_data, _hashed(enc_cfg, *_SPEED))
        stages.append(Stage("encoder", h_data, lambda: pretrain_encoder(enc_cfg), _rm(lay.encoder)))

    if cfg.train.qwen_tiny:
        from icwm.models.qwen.tiny import write_tiny_checkpoint

        seed = cfg.train.seed
        h_tok = config_hash("qwen_tiny", h_tok, seed)
        stages.append(
            Stage("qwen_tiny", h_tok, lambda: write_tiny_checkpoint(lay.qwen_tiny, seed=seed),
                  _rm(lay.qwen_tiny))
        )  # fmt: skip

    # Each model is evaluated right after it is trained, so a long run shows its first
    # numbers early; the ablations (of icwm) come last.
    for v in cfg.train.variants:
        t_cfg = train_config(cfg, lay, v)
        h_train = config_hash("train", h_data, h_tok, _hashed(t_cfg, *_SPEED_TRAIN))
        stages.append(
            Stage(
                f"train_{v}",
                h_train,
                lambda t_cfg=t_cfg: train(t_cfg, cfg.train.threads),
                _rm(lay.run_dir(v)),
            )
        )
        evals = [(v, "none")] + [(v, a) for a in cfg.eval.ablations if v == "icwm"]
        for _, ablation in evals:
            e_cfg = eval_config(cfg, lay, v, ablation)
            results = lay.results(v, ablation)
            stages.append(
                Stage(
                    f"eval_{v}" if ablation == "none" else f"ablation_{ablation}",
                    config_hash("eval", h_train, _hashed(e_cfg, *_SPEED_EVAL)),
                    lambda e_cfg=e_cfg: evaluate(e_cfg),
                    _rm(results, results.parent / "gifs" / f"{v}_{ablation}_random"),
                )
            )
    return stages


def result_files(cfg: PipelineConfig, lay: Layout) -> list[Path]:
    """The results files the report reads, main runs first."""
    files = [lay.results(v) for v in cfg.train.variants]
    return files + [lay.results("icwm", a) for a in cfg.eval.ablations]
