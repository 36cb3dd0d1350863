"""``load_policy(checkpoint_dir, **options) -> Policy``: what evaluation and serving call."""

from __future__ import annotations

import os
from typing import Any

from icwm.policy.base import (
    AblationMode,
    ContextSampling,
    GeometryClips,
    GeometryReads,
    RaySource,
)
from icwm.policy.icwm_policy import ModelPolicy
from icwm.types import Ablation


def load_policy(
    checkpoint_dir: str | os.PathLike,
    n_context: int | None = None,
    context_sampling: ContextSampling = "per_step",
    ablation: Ablation = "none",
    use_cache: bool = True,
    seed: int = 0,
    device: str = "cpu",
    ablation_mode: AblationMode = "auto",
    ray_source: RaySource = "estimate",
    ray_truth_azimuth_error_deg: float = 0.0,
    tcp_detector: str | os.PathLike | None = None,
    geometry_reads: GeometryReads = "azimuth",
    geometry_clips: GeometryClips = "drawn",
    geometry_outliers: float = 0.0,
    **unknown: Any,
) -> ModelPolicy:
    """A ModelPolicy from a training run directory (its latest checkpoint) or a checkpoint
    directory, via ``icwm.train.checkpoint.load_model``. Options: see ModelPolicy."""
    if unknown:
        raise TypeError(
            f"load_policy got unknown options {sorted(unknown)}; valid: n_context, "
            "context_sampling, ablation, use_cache, seed, device, ablation_mode, ray_source, "
            "ray_truth_azimuth_error_deg, tcp_detector, geometry_reads, geometry_clips, "
            "geometry_outliers"
        )
    from icwm.train.checkpoint import load_model

    model, tokenizer, _cfg = load_model(checkpoint_dir, device=device)
    detector = None
    if tcp_detector:  # ray_source="clips_geometry"'s TCP finder (ModelPolicy checks the pair)
        from icwm.models.clip_geometry import TcpDetector

        detector = TcpDetector.load(tcp_detector)
    return ModelPolicy(
        model, tokenizer, n_context=n_context, context_sampling=context_sampling,
        ablation=ablation, use_cache=use_cache, seed=seed, ablation_mode=ablation_mode,
        ray_source=ray_source, ray_truth_azimuth_error_deg=ray_truth_azimuth_error_deg,
        tcp_detector=detector, geometry_reads=geometry_reads, geometry_clips=geometry_clips,
        geometry_outliers=geometry_outliers,
    )  # fmt: skip
