"""The settings each job of a dataset was run with, so that a resume uses the same.

Episode ids and view keys say *which* unit of work a file holds (task, seed, morphology;
the camera), not every setting that shaped it: rerunning ``collect`` with other
distractors, or ``render`` at another image size, into the same directory would otherwise
skip what exists and mix two datasets in one. Each job records its settings in the
dataset's manifest (``icwm_dataset.json``, field ``settings``) on its first run; a later
run with other settings is refused, naming the fields (a new directory or ``--overwrite``
is the way out).
"""

from __future__ import annotations

import json
from typing import Any

from icwm.data.store import MANIFEST, TMP_PREFIX, DatasetError, EpisodeStore, read_json
from icwm.io import write_json_atomic


def recorded_settings(store: EpisodeStore, job: str) -> dict[str, Any] | None:
    """What ``job`` ("collect", "render", "probe/random", ...) recorded, or None."""
    recorded = read_json(store.root / MANIFEST).get("settings", {})
    if not isinstance(recorded, dict):
        raise DatasetError(f"{store.root / MANIFEST}: field 'settings' must be an object")
    return recorded.get(job)


def record_settings(store: EpisodeStore, job: str, settings: dict[str, Any] | None) -> None:
    """Record (None: forget) the settings of ``job`` in the manifest (atomically)."""
    manifest = read_json(store.root / MANIFEST)
    recorded = dict(manifest.get("settings") or {})
    if settings is None:
        recorded.pop(job, None)
    else:
        recorded[job] = settings
    write_json_atomic(store.root / MANIFEST, {**manifest, "settings": recorded}, TMP_PREFIX)


def settings_diff(recorded: dict[str, Any], now: dict[str, Any], keys=None) -> list[str]:
    """Names of the fields that differ (compared as JSON: tuples equal lists)."""
    now = json.loads(json.dumps(now))
    keys = sorted(set(recorded) | set(now)) if keys is None else sorted(keys)
    return [k for k in keys if recorded.get(k) != now.get(k)]


def check_settings(
    store: EpisodeStore, job: str, settings: dict[str, Any], fallback: dict | None = None
) -> None:
    """Refuse to resume ``job`` with other ``settings`` than it recorded, naming the fields
    that differ; record them on the first run. ``fallback``: what to compare with when
    nothing is recorded (a dataset written before settings were recorded)."""
    recorded, keys = recorded_settings(store, job), None
    if recorded is None and fallback is not None:
        recorded = {k: fallback[k] for k in settings if k in fallback}
        keys = set(recorded)
    if recorded:
        diff = settings_diff(recorded, settings, keys)
        if diff:
            now = json.loads(json.dumps(settings))
            fields = ", ".join(f"{k}: {recorded.get(k)!r} -> {now.get(k)!r}" for k in diff)
            raise DatasetError(
                f"{store.root} holds `{job}` output made with other settings ({fields}; "
                "recorded -> now): use a new directory, or --overwrite to discard it"
            )
    if recorded_settings(store, job) is None:
        record_settings(store, job, settings)
