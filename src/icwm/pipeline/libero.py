"""The pipeline's LIBERO data stage (``DataStage.env == "libero"``).

Demos are scripted-expert runs written as robomimic HDF5 files (``icwm libero collect``)
or official LIBERO files (``DataStage.libero_hdf5``); both are replayed the OpenVLA way
into the dataset (``icwm libero replay``, states only; ``icwm.data.libero``). The generic
stages then render the training azimuths, record the probe pools and evaluate with the
backend config ``icwm.eval.libero_backend.LiberoBackend()`` (``steps.eval_backend``):
every LIBERO step of one process shares one scene per task
(``icwm.envs.libero.env.shared_env``).
"""

from __future__ import annotations

import glob
from pathlib import Path
from typing import Any

from icwm.pipeline.config import PipelineConfig


def hdf5_dir(root: Path) -> Path:
    return root / "libero_hdf5"


def collect_config(cfg: PipelineConfig, root: Path):
    from icwm.data.libero import CollectConfig

    d = cfg.data
    return CollectConfig(out=str(hdf5_dir(root)), tasks=d.tasks, episodes=d.collect.episodes,
                         workers=d.render.workers)  # fmt: skip


def replay_config(cfg: PipelineConfig, root: Path, files: tuple[str, ...]):
    from icwm.data.libero import ReplayConfig

    d = cfg.data
    return ReplayConfig(
        files=files, out=str(root / "dataset"), azimuths="none", image_size=d.render.image_size,
        render_size=d.render.image_size, workers=d.render.workers,
        max_demos=d.collect.episodes if d.libero_hdf5 else 0,
    )  # fmt: skip


def demo_files(cfg: PipelineConfig, root: Path) -> tuple[str, ...]:
    pattern = cfg.data.libero_hdf5 or str(hdf5_dir(root) / "*.hdf5")
    files = tuple(sorted(glob.glob(pattern)))
    if not files:
        raise FileNotFoundError(f"no LIBERO demo files match {pattern!r}")
    return files


def collect_and_replay(cfg: PipelineConfig, root: Path) -> int:
    """Scripted-expert demos (unless official files are given), then their replay into
    ``root/dataset``; returns the episodes the dataset holds."""
    from icwm.data.libero import collect, replay
    from icwm.data.store import EpisodeStore

    if not cfg.data.libero_hdf5:
        collect(collect_config(cfg, root))
    replay(replay_config(cfg, root, demo_files(cfg, root)))
    n = len(EpisodeStore(root / "dataset").episode_ids())
    if n == 0:
        raise RuntimeError("no LIBERO demo replayed successfully: nothing to train on")
    return n


def collect_digest_parts(cfg: PipelineConfig) -> dict[str, Any]:
    """What the collect stage's result depends on."""
    d = cfg.data
    return {"env": "libero", "tasks": d.tasks, "episodes": d.collect.episodes,
            "image_size": d.render.image_size, "libero_hdf5": d.libero_hdf5}  # fmt: skip
