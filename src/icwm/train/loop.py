"""The training loop, on Hugging Face ``accelerate``.

One code path for this CPU, one GPU (``--mixed-precision bf16``) and many GPUs
(``accelerate launch -m icwm train ...`` or torchrun): accelerate wraps the model in DDP
and handles autocast / gradient scaling; the data stream (``icwm.train.batches``) is ours,
so it stays a function of (seed, step) and resumes exactly.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from icwm.errors import PathExistsError
from icwm.io import write_text_atomic
from icwm.train import checkpoint as ckpt_io
from icwm.train.augment import random_shift, step_generator
from icwm.train.batches import (
    ActionTokenCollate,
    SeededItems,
    SharedContextPool,
    StepBatchSampler,
    global_batch,
)
from icwm.train.conditions import write_conditions
from icwm.train.config import (
    RESUMABLE_CHANGES,
    TrainConfig,
    config_diff,
    config_from_dict,
    config_to_dict,
)
from icwm.train.optim import build_optimizer, build_scheduler


class LossModule(nn.Module):
    """``forward(batch) = model.loss(batch)``: DDP only syncs gradients correctly through
    the wrapped module's ``forward``, and the ActionModel's entry point is ``loss``."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: dict[str, Any]) -> torch.Tensor:
        return self.model.loss(batch)


def _check_resume(cfg: TrainConfig, ckpt: Path) -> None:
    """Refuse a checkpoint whose model, data or tokenizer differ from ``cfg``; warn about
    other changes (they make the continuation differ from an uninterrupted run)."""
    try:
        saved = config_from_dict(TrainConfig, json.loads((ckpt / "config.json").read_text()))
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise ckpt_io.CheckpointError(f"checkpoint {ckpt}: cannot read config.json ({e})") from e
    diff = [d for d in config_diff(saved, cfg) if d not in RESUMABLE_CHANGES]
    fatal = [d for d in diff if d.split(".")[0] in ("model", "data", "tokenizer")]
    if fatal:
        raise ckpt_io.CheckpointError(
            f"cannot resume from {ckpt}: the run's config differs in {fatal} "
            f"(checkpoint: {[_get(saved, d) for d in fatal]}, now: {[_get(cfg, d) for d in fatal]})"
        )
    if _dir_digest(Path(cfg.tokenizer)) != _dir_digest(ckpt / "tokenizer"):
        raise ckpt_io.CheckpointError(
            f"cannot resume from {ckpt}: the tokenizer in {cfg.tokenizer} differs from the "
            "one this run was trained with (its copy is in the checkpoint's tokenizer/)"
        )
    if diff:
        warnings.warn(
            f"resuming {ckpt} with changed {diff}: the result will not match an uninterrupted run",
            stacklevel=2,
        )


def _dir_digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(path).as_posix().encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def _get(cfg: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _prepare_run_dir(cfg: TrainConfig, accelerator: Any) -> Path | None:
    """Create the run directory; returns the checkpoint to resume from (or None)."""
    run_dir = Path(cfg.out)
    ckpt_root = run_dir / "checkpoints"
    ckpt = ckpt_io.latest_checkpoint(ckpt_root) if ckpt_root.is_dir() else None
    if ckpt is not None and not cfg.resume:
        raise PathExistsError(
            f"{run_dir} already holds checkpoints (latest {ckpt.name}); pass --resume to "
            "continue it or choose another --out"
        )
    if ckpt is not None:
        _check_resume(cfg, ckpt)
    if accelerator.is_main_process:
        run_dir.mkdir(parents=True, exist_ok=True)
        tok_copy = run_dir / "tokenizer"
        if Path(cfg.tokenizer).resolve() != tok_copy.resolve():
            tmp = run_dir / ".tmp-tokenizer"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(cfg.tokenizer, tmp)
            shutil.rmtree(tok_copy, ignore_errors=True)
            tmp.rename(tok_copy)
        write_text_atomic(run_dir / "config.json", _config_json(cfg))
        write_conditions(cfg, run_dir)  # what evaluation defaults to (icwm.eval.conditions)
    accelerator.wait_for_everyone()
    return ckpt


def log_trackers(log_with: str) -> list[str]:
    """``TrainConfig.log_with`` -> accelerate tracker names; wandb must be installed."""
    names = [] if log_with == "none" else log_with.split("+")
    if "wandb" in names:
        import importlib.util

        if importlib.util.find_spec("wandb") is None:
            raise ImportError(
                f"--log-with {log_with} needs Weights & Biases: pip install wandb "
                "(or use --log-with tensorboard)"
            )
    return names


def _config_json(cfg: TrainConfig) -> str:
    return json.dumps(config_to_dict(cfg), indent=2)


def fit(
    cfg: TrainConfig,
    model: nn.Module,
    dataset: Any,
    collate: Callable[[list[dict]], dict],
    tokenizer: Any,
    *,
    stop_after: int | None = None,
) -> Path:
    """Train ``model`` (an ActionModel, freshly built) on ``dataset`` for ``cfg.steps``
    optimiser steps, resuming from ``<out>/checkpoints/latest`` when ``cfg.resume``.

    ``stop_after`` ends the run early after that many steps *of this call* as if it were
    killed (tests use it to interrupt a run between checkpoints). Returns the run dir.
    """
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState
    from accelerate.utils import DistributedDataParallelKwargs, send_to_device
    from tqdm.auto import tqdm

    # Several runs in one process (the quickstart trains mv, exp and icwm) may ask for
    # different precisions; accelerate keeps one global state that would refuse that. The
    # process group (PartialState) is kept.
    AcceleratorState._reset_state()
    # find_unused_parameters: an MV model never touches its clip encoder.
    ddp = DistributedDataParallelKwargs(find_unused_parameters=True)
    # cpu=True without CUDA: otherwise accelerate ignores torchrun's WORLD_SIZE on a CPU
    # machine and starts independent processes that all write the same run directory.
    trackers: list = log_trackers(cfg.log_with)
    if "wandb" in trackers:  # an instance: its project is "icwm", not the TensorBoard dir name
        from accelerate.tracking import WandBTracker

        wandb = WandBTracker(
            "icwm", name=Path(cfg.out).name, config=config_to_dict(cfg), resume="allow"
        )
        trackers = [wandb if t == "wandb" else t for t in trackers]
    accelerator = Accelerator(
        mixed_precision=cfg.mixed_precision,
        cpu=not torch.cuda.is_available(),
        kwargs_handlers=[ddp],
        log_with=trackers or None,
        project_dir=cfg.out,
    )
    launched = int(os.environ.get("WORLD_SIZE", "1"))
    if launched != accelerator.num_processes:
        raise RuntimeError(
            f"launched with WORLD_SIZE={launched} but accelerate set up "
            f"{accelerator.num_processes} process(es); check the launcher configuration"
        )
    resume_from = _prepare_run_dir(cfg, accelerator)
    run_dir = Path(cfg.out)

    optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.betas)
    # The scheduler is stepped by hand, not prepared: accelerate's wrapper would step it
    # once per process per step.
    scheduler = build_scheduler(optimizer, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    if resume_from is not None:  # the full weights, before FSDP / ZeRO shard them
        ckpt_io.verify_checkpoint(resume_from)
        ckpt_io.load_weights(model, resume_from)
    wrapped, optimizer = accelerator.prepare(LossModule(model), optimizer)
    unwrapped = accelerator.unwrap_model(wrapped).model

    start_step, samples_seen = 0, 0
    if resume_from is not None:  # restores RNG states last: nothing random may follow
        state = ckpt_io.load_training_state(
            resume_from,
            accelerator=accelerator,
            model=unwrapped,
            optimizer=optimizer,
            scheduler=scheduler,
            weights=False,
        )
        start_step, samples_seen = state["step"], state["samples_seen"]
        accelerator.print(f"resumed from {resume_from} at step {start_step}")

    if cfg.context_pool_per_view and model.variant == "icwm":
        if not model.reads_context_pool:
            raise ValueError(
                f"context_pool_per_view needs a backbone that reads a shared clip pool; "
                f"{type(model).__name__} does not (set --context-pool-per-view 0)"
            )
        collate = SharedContextPool(collate, cfg.context_pool_per_view)
    sampler = StepBatchSampler(
        len(dataset),
        cfg.batch_size,
        cfg.seed,
        start_step,
        cfg.steps,
        rank=accelerator.process_index,
        world_size=accelerator.num_processes,
    )
    loader = torch.utils.data.DataLoader(
        SeededItems(dataset),
        batch_sampler=sampler,
        collate_fn=ActionTokenCollate(collate, tokenizer, yaw_frame=_yaw_frame(cfg)),
        num_workers=cfg.num_workers,
        pin_memory=accelerator.device.type == "cuda",
        # Its own generator, so making the iterator does not draw from the global RNG.
        generator=torch.Generator().manual_seed(cfg.seed),
    )

    if trackers:  # TensorBoard writes <out>/tb (the tracker's run name), as before
        accelerator.init_trackers("tb", init_kwargs={"tensorboard": {"purge_step": start_step}})
    # off on the other ranks; on the main one tqdm's default, which TQDM_DISABLE sets (the
    # pipeline's side processes: icwm.pipeline.schedule)
    quiet = {} if accelerator.is_main_process else {"disable": True}
    bar = tqdm(
        total=cfg.steps,
        initial=start_step,
        desc=f"train {getattr(unwrapped, 'variant', '')}".strip(),
        dynamic_ncols=True,
        **quiet,
    )
    last_step = cfg.steps if stop_after is None else min(cfg.steps, start_step + stop_after)
    window_loss = torch.zeros((), device=accelerator.device)
    window_steps, window_start = 0, time.perf_counter()
    wrapped.train()
    for step, batch in zip(range(start_step, last_step), loader, strict=False):
        batch = send_to_device(batch, accelerator.device)
        if cfg.random_crop:
            shifts = step_generator(cfg.seed, step, accelerator.process_index)
            batch = random_shift(batch, cfg.random_crop, shifts)
        with accelerator.autocast():
            loss = wrapped(batch)
        accelerator.backward(loss)
        if cfg.grad_clip > 0:
            grad_norm = accelerator.clip_grad_norm_(wrapped.parameters(), cfg.grad_clip)
        else:
            grad_norm = accelerator.clip_grad_norm_(wrapped.parameters(), float("inf"))
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        samples_seen += cfg.batch_size
        window_loss += loss.detach().float()
        window_steps += 1
        bar.update(1)

        done = step + 1
        if done % cfg.log_every == 0 or done == last_step:
            mean_loss = accelerator.reduce(window_loss / window_steps, "mean").item()
            if not torch.isfinite(torch.tensor(mean_loss)):
                raise FloatingPointError(
                    f"training loss is {mean_loss} at step {done}; lower --lr or use "
                    "--mixed-precision no (last good checkpoint kept)"
                )
            elapsed = time.perf_counter() - window_start
            rate = window_steps * cfg.batch_size / max(elapsed, 1e-9)
            lr = scheduler.get_last_lr()[0]
            bar.set_postfix(loss=f"{mean_loss:.4f}", lr=f"{lr:.2e}", samples_s=f"{rate:.0f}")
            if trackers:  # accelerate logs on the main process only
                scalars = {
                    "train/loss": mean_loss,
                    "train/lr": lr,
                    "train/grad_norm": float(grad_norm),
                    "train/samples_per_s": rate,
                }
                accelerator.log(scalars, step=done)
            window_loss.zero_()
            window_steps, window_start = 0, time.perf_counter()

        if done % cfg.ckpt_every == 0 or done == cfg.steps:
            _, epochs = global_batch(step, len(dataset), cfg.batch_size, cfg.seed)
            epoch = int(epochs[-1])
            # Every process takes part (FSDP / ZeRO-3 gather the shards); keys of LossModule.
            full = accelerator.get_state_dict(wrapped)
            state_dict = (
                None
                if full is None or not accelerator.is_main_process
                else {k.removeprefix("model."): v for k, v in full.items()}
            )
            ckpt_io.save_checkpoint(
                run_dir / "checkpoints",
                done,
                accelerator=accelerator,
                model=unwrapped,
                optimizer=optimizer,
                scheduler=scheduler,
                trainer_state={
                    "step": done,
                    "epoch": epoch,
                    "samples_seen": samples_seen,
                    "world_size": accelerator.num_processes,
                    "time": time.time(),
                },
                config_json=_config_json(cfg),
                tokenizer_dir=run_dir / "tokenizer",
                keep=cfg.keep_checkpoints,
                state_dict=state_dict,
            )
    bar.close()
    accelerator.wait_for_everyone()
    accelerator.end_training()
    return run_dir


def _yaw_frame(cfg: TrainConfig) -> bool:
    """Whether the targets are tokenised in the camera's yaw frame (``action_frame``)."""
    return cfg.model.backbone == "small" and cfg.model.small.action_frame == "camera_yaw"
