"""The conditions a model was trained under, recorded next to its config (``conditions.json``).

Evaluation and the analyses default to these (``icwm.eval.conditions``), so a checkpoint
is evaluated on its own tasks, scene layout, observations and camera rather than on the
library's defaults. What the run knows when it trains:

- from the model config: observation mode and image size;
- from the dataset it reads (``icwm.data.store``): the tasks of its episodes, the scene
  layout its demos were collected in, and the camera (elevation, distance, field of view)
  of its rendered views (the most common one where several camera settings were rendered);
- from the experiment around it, when the run directory is ``<out>/checkpoints/<run>`` of
  an ``icwm run`` / ``icwm quickstart`` output (whose ``<out>/config.json`` is the pipeline
  config, written before training starts): the task list, env, layout and camera of its
  data stage and the executed steps per chunk and probes per episode of its eval stage.

The file is plain JSON (only reading, never importing, the pipeline's config: train/ sits
below pipeline/). A field that cannot be known is ``null``; readers use their default.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

CONDITIONS_FILE = "conditions.json"
FORMAT = "icwm-train-conditions/1"
VIEW_SCAN = 64  # episodes whose views are read for the camera (settings cycle by episode)
FIELDS = (
    "env", "tasks", "layout", "obs_mode", "image_size", "elevation_deg", "camera_distance",
    "fovy_deg", "execute_steps", "n_probes",
)  # fmt: skip


def _dataset_facts(path: str) -> dict[str, Any]:
    """Tasks, layout and the rendered views' camera of a dataset ({} where unreadable)."""
    from icwm.data.settings import recorded_settings
    from icwm.data.store import EpisodeStore

    facts: dict[str, Any] = {}
    try:
        store = EpisodeStore(path)
        ids = store.episode_ids()
    except Exception:  # noqa: BLE001 - a missing or foreign dataset: nothing to add
        return facts
    collect = recorded_settings(store, "collect") or {}
    if collect.get("layout"):
        facts["layout"], facts["env"] = collect["layout"], "tabletop"
    tasks, cameras = [], Counter()
    for i, eid in enumerate(ids):
        try:
            tasks.append(store.meta(eid)["task"])
            for key in store.view_keys(eid) if i < VIEW_SCAN else ():
                cam = store.view_meta(eid, key)["psi"]["camera"]
                cameras[(cam["elevation_deg"], cam["distance"], cam["fovy_deg"])] += 1
        except Exception:  # noqa: BLE001,S112 - a damaged episode: the others decide
            continue
    if tasks:
        facts["tasks"] = ",".join(sorted(set(tasks)))
    if cameras:
        el, dist, fov = cameras.most_common(1)[0][0]
        facts.update(elevation_deg=el, camera_distance=dist, fovy_deg=fov)
    return facts


def _pipeline_facts(run_dir: Path) -> dict[str, Any]:
    """What the pipeline config around ``<out>/checkpoints/<run>`` says ({} if none)."""
    from icwm.envs.psi import CameraConfig

    path = run_dir.resolve().parent.parent / "config.json"
    if run_dir.resolve().parent.name != "checkpoints" or not path.is_file():
        return {}
    try:
        cfg = json.loads(path.read_text())
        data, ev = cfg["data"], cfg["eval"]
        # The stage configs nest the jobs' own (data.collect / data.render, eval.harness);
        # pipeline configs written before 2026-12-16 held those fields flat.
        collect, render = data.get("collect", data), data.get("render", data)
        harness = ev.get("harness", ev)
        facts = {
            "env": data.get("env", "tabletop"), "tasks": data["tasks"],
            "layout": collect.get("layout", "box"),
            "camera_distance": render.get("distance", data.get("camera_distance")),
            # the nominal camera its evaluation uses (one of data.camera_settings if given)
            "elevation_deg": CameraConfig.elevation_deg,
            "fovy_deg": render.get("fovy_deg"), "execute_steps": harness.get("execute_steps"),
            "n_probes": harness.get("n_probes"),
        }  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError):
        return {}  # not a pipeline config
    if facts["env"] == "libero":
        facts["layout"] = None  # LIBERO scenes have no tabletop layout
    return {k: v for k, v in facts.items() if v is not None}


def training_conditions(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """The conditions of a run of TrainConfig ``cfg`` in ``run_dir`` (see the module doc).

    The pipeline's values win over the dataset's (they name tasks as the evaluation does,
    e.g. LIBERO's ``libero_object:0``); the model config's obs mode and image size win
    over both. Every key of FIELDS is present (``None``: unknown)."""
    out: dict[str, Any] = dict.fromkeys(FIELDS)
    out.update(_dataset_facts(cfg.data.path))
    out.update(_pipeline_facts(Path(run_dir)))
    out.update(obs_mode=cfg.model.obs_mode, image_size=cfg.model.image_size)
    return {"format": FORMAT, **out}


def write_conditions(cfg: Any, run_dir: str | Path) -> Path:
    """Record ``training_conditions`` as ``<run_dir>/conditions.json`` (atomically)."""
    from icwm.train.checkpoint import write_text_atomic

    path = Path(run_dir) / CONDITIONS_FILE
    write_text_atomic(path, json.dumps(training_conditions(cfg, run_dir), indent=2) + "\n")
    return path


def read_conditions(run_or_ckpt: str | Path) -> dict[str, Any] | None:
    """The recorded conditions of a run directory or of one of its checkpoints
    (``<run>/checkpoints/step_*``); None where the run recorded none (older runs)."""
    p = Path(run_or_ckpt)
    for cand in (p / CONDITIONS_FILE, p.parent.parent / CONDITIONS_FILE):
        if cand.is_file():
            data = json.loads(cand.read_text())
            if not isinstance(data, dict) or data.get("format") != FORMAT:
                raise ValueError(f"{cand}: not an icwm conditions file (format {FORMAT})")
            return data
    return None
