import math

import pytest
import torch

from icwm.train.optim import build_optimizer, build_scheduler, param_groups, warmup_cosine
from support.train_toys import ToyModel


def test_only_matrices_are_decayed():
    model = ToyModel()
    decay, no_decay = param_groups(model, 1e-4)
    names = {id(p): n for n, p in model.named_parameters()}
    assert sorted(names[id(p)] for p in decay["params"]) == ["head.weight", "inp.weight"]
    assert sorted(names[id(p)] for p in no_decay["params"]) == [
        "head.bias",
        "inp.bias",
        "norm.bias",
        "norm.weight",
        "pos.weight",
    ]
    assert decay["weight_decay"] == 1e-4 and no_decay["weight_decay"] == 0.0


def test_tied_embedding_listed_once_and_undecayed():
    emb = torch.nn.Embedding(10, 4)
    head = torch.nn.Linear(4, 10, bias=False)
    head.weight = emb.weight
    model = torch.nn.Sequential(emb, head)
    decay, no_decay = param_groups(model, 0.1)
    assert decay["params"] == [] and len(no_decay["params"]) == 1


def test_schedule_warms_up_linearly_then_decays_by_cosine():
    lrs = [warmup_cosine(s, 10, 110, 0.0) for s in range(120)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(lrs[:10], lrs[1:10], strict=False))
    assert lrs[60] == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lrs[110] == pytest.approx(0.0, abs=1e-12) and lrs[119] == lrs[110]
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:], strict=False))
    assert warmup_cosine(110, 10, 110, 0.1) == pytest.approx(0.1)


def test_scheduler_drives_the_optimizer_lr():
    model = ToyModel()
    opt = build_optimizer(model, lr=1e-3, weight_decay=1e-4, betas=(0.9, 0.95))
    sched = build_scheduler(opt, warmup_steps=4, total_steps=20)
    seen = []
    for _ in range(20):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen[0] == pytest.approx(2.5e-4) and max(seen) == pytest.approx(1e-3)
    assert seen[-1] < 1e-4
    with pytest.raises(ValueError, match="warmup_steps"):
        build_scheduler(opt, warmup_steps=-1, total_steps=20)
