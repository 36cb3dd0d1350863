"""The quickstart pipeline: the cross-view experiment end to end (``icwm quickstart``)."""

from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.presets import PRESETS
from icwm.pipeline.run import run_pipeline

__all__ = ["PRESETS", "PipelineConfig", "run_pipeline"]
