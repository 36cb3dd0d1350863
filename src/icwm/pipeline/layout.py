"""Where a pipeline run writes (``Layout``) and what its runs and evaluated models are
called: ``run_name`` / ``runs`` for the training runs, ``models`` for every row the report
has (the runs, then icwm_geo: an icwm run read through its clips' geometry)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from icwm.pipeline.config import PipelineConfig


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

    @property
    def tcp_probes(self) -> Path:
        """The run's probe pools recorded again with keypoints (the TCP detector's data)."""
        return self.root / "tcp_probes"

    @property
    def tcp_detector(self) -> Path:
        return self.root / "tcp_detector"

    def run_dir(self, run: str) -> Path:
        """A training run by its name (``run_name``: the variant, or variant_s<seed>)."""
        return self.root / "checkpoints" / run

    def results(self, run: str, ablation: str = "none") -> Path:
        name = run if ablation == "none" else f"{run}_{ablation}"
        return self.root / "results" / f"{name}.jsonl"

    def more_results(self, run: str) -> Path:
        """The held-out azimuths' further scenes (``EvalStage.heldout_episodes``)."""
        return self.root / "results" / "more" / f"{run}.jsonl"

    def shift_results(self, run: str, axis: str, value: float) -> Path:
        """Results at a configuration no training view had (``EvalStage.shifts``)."""
        return self.root / "results" / "shifts" / f"{shift_label(run, axis, value)}.jsonl"


# How the shift axes are spelt in stage and file names: distance was camera_distance
# when the first science runs stored their results, and those names stay valid.
_STORED_AXIS = {"distance": "camera_distance"}


def shift_label(run: str, axis: str, value: float) -> str:
    """``run@axis=value``, the name of a shift's stage (after ``shift_``) and results."""
    return f"{run}@{_STORED_AXIS.get(axis, axis)}={value:g}"


def run_name(cfg: PipelineConfig, variant: str, seed: int) -> str:
    """``variant`` for a one-seed preset (the quickstart's layout), else variant_s<seed>."""
    return variant if len(cfg.train.seeds) == 1 else f"{variant}_s{seed}"


def runs(cfg: PipelineConfig) -> list[tuple[str, int, str]]:
    """Every training run as (variant, seed, run name), seeds inner."""
    return [(v, s, run_name(cfg, v, s)) for v in cfg.train.variants for s in cfg.train.seeds]


GEO_MODEL, GEO_SUFFIX = "icwm_geo", "_clips_geometry"


def models(cfg: PipelineConfig) -> list[tuple[str, int, str]]:
    """Every evaluated model as (name, seed, results name): the runs, then each icwm run
    read with its clips' geometry ("icwm_geo", ``train.tcp_detector_steps``)."""
    out = runs(cfg)
    if cfg.train.tcp_detector_steps:
        out += [(GEO_MODEL, s, run + GEO_SUFFIX) for v, s, run in runs(cfg) if v == "icwm"]
    return out


def eval_stage_name(
    label: str, variant: str, ablation: str = "none", shift: tuple[str, float] | None = None
) -> str:
    """The stage that evaluates results name ``label`` (a run, or a run + GEO_SUFFIX) of
    ``variant``: eval_, ablation_ or shift_ (``plan`` and the dry run name them alike)."""
    if shift is not None:
        return f"shift_{shift_label(label, *shift)}"
    if ablation == "none":
        return f"eval_{label}"
    if label == variant:
        return f"ablation_{ablation}"  # the one-seed quickstart's stage names
    return f"ablation_{label}_{ablation}"
