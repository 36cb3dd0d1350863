"""``icwm run --preset qwen-tiny``: the whole pipeline on the tiny random Qwen2.5-VL
(about 2.5 min at load 10 on the 2 shared cores). Asserts the path, not success."""

from __future__ import annotations

import json
from collections import Counter

import pytest

pytest.importorskip("transformers", minversion="5.0")

from icwm import cli  # noqa: E402
from icwm.eval.results import azimuth_split  # noqa: E402
from icwm.pipeline import PRESETS  # noqa: E402
from icwm.pipeline.steps import Layout, result_files  # noqa: E402


@pytest.mark.slow
def test_qwen_tiny_preset_runs_end_to_end(tmp_path):
    out = tmp_path / "qwen-tiny"
    cli.main(["run", "--preset", "qwen-tiny", "--out", str(out)])
    cfg, lay = PRESETS["qwen-tiny"], Layout(out)
    assert (lay.root / "report.md").is_file() and (lay.qwen_tiny / "config.json").is_file()
    stages = {p.stem for p in (lay.root / "stages").glob("*.json")}
    assert {"collect", "render", "probe", "tokenizer", "qwen_tiny", "train_icwm"} <= stages
    for v in cfg.train.variants:
        saved = json.loads((lay.run_dir(v) / "config.json").read_text())["model"]
        assert saved["backbone"] == "qwen" and saved["qwen"]["image_size"] == 56
    for f in result_files(cfg, lay):
        recs = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
        assert recs and all(r["error"] is None and r["steps"] > 0 for r in recs), f
    icwm = [json.loads(line) for line in lay.results("icwm").read_text().splitlines()]
    splits = Counter(azimuth_split(r["azimuth_deg"]) for r in icwm)
    assert splits == {"seen": 2, "unseen": 2}
    assert {r["n_context"] for r in icwm} == {5}
