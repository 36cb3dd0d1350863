"""The fields of the pipeline's nested job configs that the pipeline fills in itself
(``SET_BY_PIPELINE``, checked by ``check_set_by_pipeline``), and the flags of ``icwm run``
renamed when the stages came to hold the jobs' own configs (``RENAMED_FLAGS``)."""

from __future__ import annotations

import dataclasses
from typing import Any

# Fields of the nested job configs that the pipeline fills in: {stage path: {field: where
# its value comes from}}. Setting one is an error that names the place to set it instead.
_FORCE = "--force (the pipeline clears a stage's outputs when its settings change)"
_CAMERA = "data.render (or data.camera_settings)"
_RESUME = "the pipeline: a killed run resumes"
_FIXED = "a fixed value; only icwm train sets it"
SET_BY_PIPELINE: dict[str, dict[str, str]] = {
    "data.collect": {"out": "--out", "tasks": "data.tasks", "overwrite": _FORCE},
    "data.render": {
        "path": "--out", "modes": "train.model.obs_mode", "tasks": "data.tasks",
        "episode_stride": "data.camera_settings", "episode_offset": "data.camera_settings",
        "overwrite": _FORCE,
    },
    "data.probe": {
        "path": "--out", "azimuths": "data.render.azimuths (+ data.azimuth_offsets)",
        "image_size": "data.render",
        "elevation_deg": _CAMERA, "distance": _CAMERA, "fovy_deg": _CAMERA,
        "clip_steps": "train.model.clip_steps", "modes": "train.model.obs_mode",
        "workers": "data.render.workers", "overwrite": _FORCE,
    },
    "tokenizer": {
        "out": "--out", "dataset": "--out", "actions": "--out", "chunk": "train.model.chunk",
        "yaw_azimuths": "train.model.small.action_frame (the training cameras' azimuths)",
    },
    "train.run": {
        "tokenizer": "--out", "out": "--out", "seed": "train.seeds", "log_every": "train.steps",
        "encoder_init": "train.encoder_pretrain_steps", "resume": _RESUME,
    },
    "train.run.model": {"variant": "train.variants", "image_size": "data.render.image_size"},
    "train.run.data": {
        "path": "--out", "views": "data.render.azimuths (+ data.azimuth_offsets)",
        "seed": "train.seeds",
        "n_context": "train.model.n_context", "clip_steps": "train.model.clip_steps",
        "chunk": "train.model.chunk", "obs_mode": "train.model.obs_mode",
        "tasks": "data.tasks", "probe_strategy": "data.probe's pools", "in_memory": _FIXED,
        "single_view": _FIXED, "false_context": "eval.ablations (at evaluation)",
    },
    "eval.harness": {
        "checkpoint": "--out", "policy": "train.variants", "suite": "data.tasks",
        "ablation": "eval.ablations", "label": "train.variants", "out": "--out",
        "elevation_deg": "data.render", "distance": "data.render", "fovy_deg": "data.render",
        "backend": "data.collect.layout / data.env",
        "geometry_reads": "eval.icwm_geo_reads", "geometry_clips": "eval.icwm_geo_clips",
        "geometry_outliers": "eval.icwm_geo_outliers",
    },
}  # fmt: skip


def _nested(cfg: object, path: str) -> object:
    for part in path.split("."):
        cfg = getattr(cfg, part)
    return cfg


def check_set_by_pipeline(cfg: Any) -> None:
    """Refuse a value given to a field the pipeline fills in (it would be overwritten):
    each must keep the value of the stage's default (the ``PipelineConfig`` field defaults;
    ``cfg`` is a PipelineConfig, whose module imports this one)."""
    defaults = {f.name: f.default for f in dataclasses.fields(type(cfg))}
    for path, owned in SET_BY_PIPELINE.items():
        head, _, rest = path.partition(".")
        mine = _nested(cfg, path)
        base = _nested(defaults[head], rest) if rest else defaults[head]
        for name, source in owned.items():
            if getattr(mine, name) != getattr(base, name):
                flag = path.replace("train.run", "train")  # TrainStage.run's flags
                raise ValueError(
                    f"{flag}.{name} is set by the pipeline (from {source}); "
                    f"leave it at {getattr(base, name)!r}"
                )


# Flags of icwm run / icwm quickstart renamed when the stages came to hold the jobs' own
# configs (2026-12-16); the old names work for one release, with a deprecation message.
RENAMED_FLAGS = {
    "--data.episodes": "--data.collect.episodes",
    "--data.start-spread-m": "--data.collect.start-spread-m",
    "--data.layout": "--data.collect.layout",
    "--data.azimuths": "--data.render.azimuths",
    "--data.image-size": "--data.render.image-size",
    "--data.camera-distance": "--data.render.distance",
    "--data.fovy-deg": "--data.render.fovy-deg",
    "--data.workers": "--data.render.workers",
    "--data.train-probes": "--data.probe.n-probes",
    "--data.train-probes-per-scene": "--data.probe.probes-per-scene",
    # 2026-12-16: TrainStage nests icwm train's TrainConfig (its dataset config as data)
    "--train.context-source": "--train.data.context-source",
}
