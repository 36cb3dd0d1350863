"""``icwm analyze <name>``: one subcommand per analysis (a tyro Union of their configs).

Each analysis lives in its own module and is imported only when its subcommand runs.
"""

from __future__ import annotations

from typing import Annotated, Union

import tyro

from icwm.analysis.config_change import ConfigChangeConfig
from icwm.analysis.context_size import ContextSizeConfig
from icwm.analysis.emergent import EmergentConfig
from icwm.analysis.identifiability import IdentifiabilityConfig
from icwm.analysis.perturbations import MorphologyConfig, SemanticConfig
from icwm.analysis.probing import ProbingConfig
from icwm.analysis.sweep import SweepConfig
from icwm.io import load_attr

# subcommand -> (config class, "module:function")
ANALYSES = {
    "identifiability": (IdentifiabilityConfig, "icwm.analysis.identifiability:identifiability"),
    "probing": (ProbingConfig, "icwm.analysis.probing:probing"),
    "emergent": (EmergentConfig, "icwm.analysis.emergent:emergent"),
    "context-size": (ContextSizeConfig, "icwm.analysis.context_size:context_size"),
    "semantic": (SemanticConfig, "icwm.analysis.perturbations:semantic"),
    "morphology": (MorphologyConfig, "icwm.analysis.perturbations:morphology"),
    "config-change": (ConfigChangeConfig, "icwm.analysis.config_change:config_change"),
    "sweep": (SweepConfig, "icwm.analysis.sweep:sweep"),
}

AnalysisConfig = Union[  # noqa: UP007 - tyro reads the Annotated members of a typing.Union
    Annotated[IdentifiabilityConfig, tyro.conf.subcommand("identifiability")],
    Annotated[ProbingConfig, tyro.conf.subcommand("probing")],
    Annotated[EmergentConfig, tyro.conf.subcommand("emergent")],
    Annotated[ContextSizeConfig, tyro.conf.subcommand("context-size")],
    Annotated[SemanticConfig, tyro.conf.subcommand("semantic")],
    Annotated[MorphologyConfig, tyro.conf.subcommand("morphology")],
    Annotated[ConfigChangeConfig, tyro.conf.subcommand("config-change")],
    Annotated[SweepConfig, tyro.conf.subcommand("sweep")],
]


def analyze(cfg: AnalysisConfig) -> None:
    """Analyses of trained policies; each writes analysis_<name>.md (+ CSV / PNG) into
    --out-dir, which ``icwm report`` gathers."""
    for config_type, target in ANALYSES.values():
        if type(cfg) is config_type:
            load_attr(target, "analysis", wrap=False)(cfg)
            return
    valid = ", ".join(ANALYSES)
    raise SystemExit(f"icwm analyze: unknown analysis config {type(cfg).__name__}; valid: {valid}")
