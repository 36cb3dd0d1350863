"""``icwm quickstart`` and ``icwm run --preset NAME``: the cross-view experiment in one
command (see ``icwm.pipeline``; presets tiny, cpu, cpu-large, gpu).

icwm quickstart                        # the cpu preset into runs/quickstart
icwm run --preset tiny --out /tmp/qs   # CI-sized
icwm quickstart --eval.episodes 10     # any stage setting can be overridden
"""

from __future__ import annotations

from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.owned_fields import RENAMED_FLAGS
from icwm.pipeline.presets import PRESETS
from icwm.pipeline.run import run_pipeline

__all__ = ["DEFAULT_PRESET", "PRESETS", "RENAMED_FLAGS", "PipelineConfig", "quickstart", "run"]

# Without --preset, both commands start from this one (icwm.cli reads it).
DEFAULT_PRESET = "cpu"


def quickstart(cfg: PipelineConfig) -> None:
    """Demos -> multi-view render -> FAST -> train mv/exp/exp_ray/icwm -> evaluate on the 8
    seen and 6 unseen azimuths -> context ablations -> report.md. Finished stages are
    reused. Starts from the cpu preset."""
    run_pipeline(cfg)


def run(cfg: PipelineConfig) -> None:
    """The quickstart pipeline with a named preset (``--preset``, names below)."""
    run_pipeline(cfg)
