"""``icwm run --preset libero-tiny`` end to end (slow; needs the LIBERO extra; <= 10 min
on 2 idle cores): expert demos, replay, 8-view rendering, probe pools, FAST, three
trainings, closed-loop evaluation with probing on a seen and an unseen azimuth, the
ablations, the report. Asserts structure, not success."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import pytest

pytest.importorskip("libero", reason="LIBERO extra not installed (pip install -e '.[libero]')")

from icwm.data.store import EpisodeStore, info  # noqa: E402
from icwm.envs.psi import TRAIN_AZIMUTHS  # noqa: E402
from icwm.pipeline import PRESETS, run_pipeline  # noqa: E402
from icwm.pipeline.steps import Layout, result_files  # noqa: E402

pytestmark = [pytest.mark.libero, pytest.mark.slow]


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.timeout(3600)  # ~5 min on 2 idle cores; the default 900 s is not enough busy
def test_libero_tiny_runs_every_stage(tmp_path):
    cfg = dataclasses.replace(PRESETS["libero-tiny"], out=str(tmp_path / "run"))
    report = run_pipeline(cfg)
    lay = Layout(tmp_path / "run")
    assert report.is_file() and "libero_object:0" in report.read_text()
    store = EpisodeStore(lay.dataset)
    assert store.episode_ids(), "no demo replayed"
    summary = info(str(lay.dataset))
    n_eps = len(store.episode_ids())
    assert len(summary["views"]) == len(TRAIN_AZIMUTHS)  # the 8 training azimuths
    assert set(summary["views"].values()) == {n_eps}  # every demo rendered from each
    assert len(store.probe_keys("random")) == len(TRAIN_AZIMUTHS)  # one probe pool per view
    for v in cfg.train.variants:
        recs = _records(lay.results(v))
        assert Counter(round(r["azimuth_deg"]) for r in recs) == {30: 1, 45: 1}, v
        assert all(r["error"] is None for r in recs), [r["error"] for r in recs]
        assert {r["task"] for r in recs} == {"libero_object:0"}
    for f in result_files(cfg, lay):
        assert f.is_file(), f
    icwm = _records(lay.results("icwm"))
    assert all(r["n_context"] > 0 for r in icwm)  # evaluated with probing
