"""benchmarks/bench_qwen_gpu.py runs end to end on the tiny config and refuses the 3B shape
without a GPU."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers", minversion="5.0")

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_qwen_gpu.py"


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_qwen_gpu", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_refuses_the_3b_shape_without_a_gpu(monkeypatch):
    bench = load_bench()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit, match="no CUDA GPU found.*--tiny"):
        bench.main([])


def test_tiny_run_prints_each_setting_and_its_ratio_to_mv(capsys):
    bench = load_bench()
    argv = ["--tiny", "--steps", "1", "--warmup", "0", "--contexts", "1,2", "--pool", "4"]
    rows = bench.main([*argv, "--action-tokens", "2", "--clip-tokens", "3"])
    out = capsys.readouterr().out
    names = ["mv", "icwm N=1", "icwm N=2", "icwm N=1 par", "icwm N=2 par"]
    assert [r["name"] for r in rows] == names  # both clip layouts (MV is the same in both)
    for r in rows:
        assert r["name"] in out
        assert r["uncached_ms"] > 0 and r["held_ms"] > 0 and r["resampled_ms"] > 0
    # Each clip adds two images (4 tokens + vision start/end each at 56 px) and 3 actions.
    per_clip = rows[2]["prompt_tokens"] - rows[1]["prompt_tokens"]
    assert rows[3]["prompt_tokens"] - rows[0]["prompt_tokens"] > 2 * 6 + 3  # parallel clips
    assert per_clip >= 2 * 6 + 3 and rows[1]["prompt_tokens"] - rows[0]["prompt_tokens"] > per_clip
    assert "ratios are against MV without cache" in out
