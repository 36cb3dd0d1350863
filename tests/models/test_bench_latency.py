"""icwm bench latency runs every mode and prints ratios to MV (timings are not asserted)."""

from __future__ import annotations

import pytest
import torch

from icwm.models.commands import BenchLatencyConfig, bench_latency
from icwm.models.config import SmallBackboneConfig


def test_bench_latency_reports_every_mode(capsys):
    before = torch.get_num_threads()
    try:
        medians = bench_latency(
            BenchLatencyConfig(
                obs_mode="keypoints",
                d_model=32,
                n_layer=1,
                n_head=2,
                action_ids=3,
                contexts=(2,),
                pool_size=4,
                rounds=2,
                warmup=1,
            )
        )
    finally:
        torch.set_num_threads(before)
    assert set(medians) == {"mv", "icwm N=2 uncached", "icwm N=2 hold", "icwm N=2 resample"}
    assert all(ms > 0 for ms in medians.values())
    out = capsys.readouterr().out
    assert "1.00x MV" in out and "icwm N=2 hold" in out


@pytest.mark.parametrize("n", [0, 4])
def test_min_new_tokens_fixes_the_generated_length(n):
    from icwm.models import ModelConfig, build_model
    from icwm.models.uniform import UniformTokenizer

    torch.manual_seed(0)
    model = build_model(
        ModelConfig(
            variant="mv",
            n_keypoints=4,
            chunk=1,
            max_action_tokens=7,
            small=SmallBackboneConfig(d_model=16, n_layer=1, n_head=2),
        ),
        UniformTokenizer(1),
    ).eval()

    class EndHead(torch.nn.Module):  # the end token is the greedy choice everywhere
        def __init__(self, weight):
            super().__init__()
            self.weight = weight

        def forward(self, x):
            logits = torch.zeros(*x.shape[:-1], model.end_id + 1)
            logits[..., model.end_id] = 1.0
            return logits

    model.head = EndHead(model.head.weight)
    batch = {"query_obs": torch.zeros(2, 4, 2), "instruction": ["reach", "reach"]}
    ids = model.generate(batch, min_new_tokens=n)
    assert [len(row) for row in ids] == [n, n]
