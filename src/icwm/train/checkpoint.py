"""Checkpoints: atomic to write, verified on read, enough to resume a run exactly.

Layout of a run directory::

    <run>/config.json                 resolved TrainConfig
    <run>/tokenizer/                  copy of the action tokenizer
    <run>/tb/                         TensorBoard events
    <run>/checkpoints/latest          text file naming the newest complete checkpoint
    <run>/checkpoints/step_00001000/
        model.safetensors             weights (tied tensors stored once), gathered from every
                                      process by accelerate (DDP, FSDP full state dict, ZeRO)
        optimizer.pt  scheduler.pt    torch state dicts (optimizer_rank{r}.pt per process
                                      where the optimizer is sharded: FSDP, DeepSpeed)
        rng_rank{r}.pt                python / numpy / torch (/ cuda) RNG states per process
                                      (lists, numbers, tensors: every .pt loads with
                                      ``weights_only=True``, so no pickled code runs)
        trainer_state.json            step, epoch, samples seen, world size
        config.json  tokenizer/       so one checkpoint directory is self-contained
        manifest.json                 size (and sha256) of every file, checked on load

A checkpoint is written into ``checkpoints/.tmp-step_...`` and renamed into place when it
is complete; ``latest`` is replaced atomically after that. A run killed mid-write leaves
only a temp directory, which the next save removes.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icwm.errors import UserError
from icwm.io import write_text_atomic

MODEL_FILE = "model.safetensors"
STATE_FILE = "trainer_state.json"
MANIFEST_FILE = "manifest.json"
HASH_LIMIT = 512 * 2**20  # hash files up to this size; larger ones are checked by size only


class CheckpointError(UserError, RuntimeError):
    """A checkpoint is missing, incomplete, corrupted or does not match the run."""


def step_name(step: int) -> str:
    return f"step_{step:08d}"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(2**20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest(ckpt: Path) -> dict[str, dict[str, Any]]:
    out = {}
    for p in sorted(ckpt.rglob("*")):
        if p.is_file() and p.name != MANIFEST_FILE:
            size = p.stat().st_size
            out[p.relative_to(ckpt).as_posix()] = {
                "bytes": size,
                "sha256": _sha256(p) if size <= HASH_LIMIT else None,
            }
    return out


def rng_state() -> dict[str, Any]:
    py = random.getstate()
    np_state = np.random.get_state()  # noqa: NPY002
    state = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    ckpt_root: Path,
    step: int,
    *,
    accelerator: Any,
    model: torch.nn.Module,
    optimizer: Any,
    scheduler: Any,
    trainer_state: dict[str, Any],
    config_json: str,
    tokenizer_dir: Path,
    keep: int,
    state_dict: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write checkpoint ``step`` under ``ckpt_root`` (every process calls this; ``model`` is
    the unwrapped model). ``state_dict``: its full weights as the main process holds them
    after ``accelerator.get_state_dict`` (which every process must call: under FSDP or
    ZeRO-3 it gathers the shards); None: ``model.state_dict()`` (one process, DDP).
    Returns the final directory."""
    name = step_name(step)
    tmp, final = ckpt_root / f".tmp-{name}", ckpt_root / name
    if accelerator.is_main_process:
        ckpt_root.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
    accelerator.wait_for_everyone()
    torch.save(rng_state(), tmp / f"rng_rank{accelerator.process_index}.pt")
    if optimizer_sharded(accelerator):
        torch.save(optimizer.state_dict(), tmp / f"optimizer_rank{accelerator.process_index}.pt")
    if accelerator.is_main_process:
        save_weights(model, state_dict, tmp / MODEL_FILE)
        if not optimizer_sharded(accelerator):
            torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
        torch.save(scheduler.state_dict(), tmp / "scheduler.pt")
        scaler = getattr(accelerator, "scaler", None)
        if scaler is not None:
            torch.save(scaler.state_dict(), tmp / "scaler.pt")
        (tmp / STATE_FILE).write_text(json.dumps(trainer_state, indent=2))
        (tmp / "config.json").write_text(config_json)
        shutil.copytree(tokenizer_dir, tmp / "tokenizer")
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        (tmp / MANIFEST_FILE).write_text(json.dumps(_manifest(tmp), indent=2))
        if final.exists():  # re-saving a step (e.g. after a resume): replace it whole
            old = ckpt_root / f".old-{name}"
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old)
        else:
            os.replace(tmp, final)
        write_text_atomic(ckpt_root / "latest", name + "\n")
        _prune(ckpt_root, keep)
    accelerator.wait_for_everyone()
    return final


def optimizer_sharded(accelerator: Any) -> bool:
    """Whether each process holds only its own shard of the optimizer state."""
    kind = str(getattr(accelerator, "distributed_type", ""))
    return "FSDP" in kind or "DEEPSPEED" in kind


def save_weights(
    model: torch.nn.Module, state_dict: dict[str, torch.Tensor] | None, path: Path
) -> None:
    """``state_dict`` (default ``model.state_dict()``) as safetensors, tied tensors once
    (the names ``safetensors.torch.save_model`` would drop, so ``load_model`` reads it)."""
    import safetensors.torch

    own = model.state_dict()
    state = own if state_dict is None else state_dict
    missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or extra:
        raise CheckpointError(
            f"the gathered state dict does not match the model: missing {missing[:5]}, "
            f"unexpected {extra[:5]}"
        )
    drop = {n for names in safetensors.torch._remove_duplicate_names(own).values() for n in names}
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items() if k not in drop}
    safetensors.torch.save_file(tensors, str(path), metadata={"format": "pt"})


def _prune(ckpt_root: Path, keep: int) -> None:
    done = sorted(p for p in ckpt_root.glob("step_*") if p.is_dir())
    for old in done[:-keep]:
        shutil.rmtree(old)


def latest_checkpoint(ckpt_root: Path) -> Path | None:
    pointer = ckpt_root / "latest"
    if not pointer.exists():
        return None
    ckpt = ckpt_root / pointer.read_text().strip()
    if not ckpt.is_dir():
        raise CheckpointError(f"{pointer} names {ckpt.name}, which does not exist")
    return ckpt


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint directory, or a run directory (-> its latest checkpoint)."""
    p = Path(path)
    if (p / MODEL_FILE).exists() or (p / MANIFEST_FILE).exists():
        return p
    if (p / "checkpoints").is_dir():
        ckpt = latest_checkpoint(p / "checkpoints")
        if ckpt is not None:
            return ckpt
        raise CheckpointError(f"run directory {p} has no complete checkpoint yet")
    raise CheckpointError(
        f"{p} is neither a checkpoint (no {MODEL_FILE}) nor a run directory (no checkpoints/)"
    )


def verify_checkpoint(ckpt: Path) -> None:
    """Raise CheckpointError naming the first missing, truncated or altered file."""
    manifest_path = ckpt / MANIFEST_FILE
    if not manifest_path.exists():
        raise CheckpointError(f"checkpoint {ckpt} is incomplete: {MANIFEST_FILE} is missing")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST_FILE} is not valid JSON ({e})") from e
    if not isinstance(manifest, dict):
        raise CheckpointError(
            f"{manifest_path} must map file names to {{bytes, sha256}}, not a "
            f"{type(manifest).__name__}"
        )
    root = ckpt.resolve()
    for rel, meta in manifest.items():
        p = ckpt / rel
        # Entries name files inside the checkpoint: no absolute paths, no "..", no links out.
        if (
            Path(rel).is_absolute()
            or ".." in Path(rel).parts
            or not p.resolve().is_relative_to(root)
        ):
            raise CheckpointError(f"{manifest_path}: entry {rel!r} is outside the checkpoint")
        if not isinstance(meta, dict) or not isinstance(meta.get("bytes"), int):
            raise CheckpointError(
                f"{manifest_path}: entry {rel!r} lacks an integer 'bytes' field (got {meta!r:.60})"
            )
        if not p.is_file():
            raise CheckpointError(f"checkpoint {ckpt} is missing {rel}")
        size = p.stat().st_size
        if size != meta["bytes"]:
            raise CheckpointError(
                f"checkpoint {ckpt}: {rel} has {size} bytes, expected {meta['bytes']} "
                "(truncated or overwritten)"
            )
        if meta.get("sha256") and _sha256(p) != meta["sha256"]:
            raise CheckpointError(f"checkpoint {ckpt}: {rel} is corrupted (sha256 mismatch)")


def load_weights(model: torch.nn.Module, ckpt: Path) -> None:
    """Load ``model.safetensors`` strictly, naming missing/unexpected/mis-shaped tensors."""
    import safetensors
    import safetensors.torch

    path = ckpt / MODEL_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint {ckpt} is missing {MODEL_FILE}")
    try:
        stored = safetensors.torch.load_file(str(path))
    except (safetensors.SafetensorError, OSError) as e:
        raise CheckpointError(f"{path} cannot be read ({e}); the file is corrupted") from e
    expected = model.state_dict()
    shapes = {k: tuple(v.shape) for k, v in expected.items()}
    wrong = [
        f"{k}: stored {tuple(v.shape)}, model {shapes[k]}"
        for k, v in stored.items()
        if k in shapes and tuple(v.shape) != shapes[k]
    ]
    unexpected = sorted(set(stored) - set(shapes))
    if wrong or unexpected:
        raise CheckpointError(
            f"{path} does not fit this model (was it trained with another model config?): "
            f"shape mismatches {wrong[:5]}, unexpected tensors {unexpected[:5]}"
        )
    try:  # handles tied tensors stored once
        safetensors.torch.load_model(model, str(path), strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path} does not fit this model: {e}") from e


def load_training_state(
    ckpt: Path,
    *,
    accelerator: Any,
    model: torch.nn.Module,
    optimizer: Any,
    scheduler: Any,
    weights: bool = True,
) -> dict[str, Any]:
    """Restore weights (unless ``weights=False``: the loop loads them into the unwrapped
    model before ``accelerator.prepare`` shards it), optimizer, scheduler, scaler and this
    process's RNG states from a verified checkpoint; returns its trainer_state."""
    verify_checkpoint(ckpt)
    state = json.loads((ckpt / STATE_FILE).read_text())
    if state["world_size"] != accelerator.num_processes:
        # The data stream does not depend on it, but RNG states are per process.
        raise CheckpointError(
            f"checkpoint {ckpt} was written by {state['world_size']} processes, this run has "
            f"{accelerator.num_processes}; resume with the same number of processes"
        )
    if weights:
        load_weights(model, ckpt)
    opt_file = (
        f"optimizer_rank{accelerator.process_index}.pt"
        if optimizer_sharded(accelerator)
        else "optimizer.pt"
    )
    optimizer.load_state_dict(torch.load(ckpt / opt_file, weights_only=True))
    scheduler.load_state_dict(torch.load(ckpt / "scheduler.pt", weights_only=True))
    scaler = getattr(accelerator, "scaler", None)
    if scaler is not None and (ckpt / "scaler.pt").exists():
        scaler.load_state_dict(torch.load(ckpt / "scaler.pt", weights_only=True))
    rng_file = ckpt / f"rng_rank{accelerator.process_index}.pt"
    set_rng_state(torch.load(rng_file, weights_only=True))  # lists, numbers and tensors only
    return state


def load_model(run_dir_or_ckpt: str | os.PathLike, device: str | torch.device = "cpu"):
    """(model in eval mode, tokenizer, TrainConfig) from a run directory (its latest
    checkpoint) or a checkpoint directory. For evaluation and serving."""
    from icwm.models import build_model
    from icwm.tokenizers import load_tokenizer
    from icwm.train.config import TrainConfig, config_from_dict

    ckpt = resolve_checkpoint(run_dir_or_ckpt)
    verify_checkpoint(ckpt)
    try:
        cfg = config_from_dict(TrainConfig, json.loads((ckpt / "config.json").read_text()))
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"checkpoint {ckpt}: config.json does not parse ({e})") from e
    tokenizer = load_tokenizer(str(ckpt / "tokenizer"))
    model = build_model(cfg.model, tokenizer)
    load_weights(model, ckpt)
    return model.to(device).eval(), tokenizer, cfg
