"""Training samples: a query frame, its target action chunk and N context clips of the
same configuration psi (keys: ``icwm.types.SAMPLE_KEYS``).

The Dataset itself lands in a follow-up commit; the config is fixed first because the
training code builds it.
"""

from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Which frames make up a training set, and how each sample's context is drawn."""

    path: str
    # Views to train on: an azimuth split ("train", "heldout", "all"), "stored" (every view
    # in the dataset), a comma list of degrees ("30,60"), or a tuple of psi keys / degrees.
    views: str | tuple[str, ...] = "train"
    n_context: int = 5  # N clips per sample; 0 for the MV / EXP baselines
    clip_steps: int = 5  # k: frames between a clip's o_start and o_end (= probing clip length)
    chunk: int = 5  # T: length of the target action chunk
    obs_mode: Literal["rgb", "keypoints"] = "rgb"
    context_source: Literal["segments", "probes"] = "segments"
    probe_strategy: str = "random"  # which stored probe pools, when context_source="probes"
    # The single-view reference: MV trained on this one azimuth only (overrides ``views``).
    single_view: float | None = None
    # False-context ablation: context drawn from psi rotated by +180 degrees.
    false_context: bool = False
    in_memory: bool = False  # load every used view's frames into RAM once
    tasks: tuple[str, ...] | None = None  # restrict to these tasks (None: all)
    seed: int = 0
