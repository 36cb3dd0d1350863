"""Deprecated alias of ``icwm.train.pretrain`` (encoder pretraining reads the episode store,
so it is training, not a model). Kept for one release; import ``icwm.train.pretrain``."""

from __future__ import annotations

import warnings

from icwm.train.pretrain import (  # noqa: F401
    META,
    WEIGHTS,
    EncoderPretrainConfig,
    load_encoder_init,
    pretrain,
    pretrain_encoder,
)

warnings.warn("icwm.models.pretrain moved to icwm.train.pretrain", DeprecationWarning, stacklevel=2)
