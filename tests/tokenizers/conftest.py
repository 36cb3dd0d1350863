"""Shared synthetic data: smooth 7-D trajectories with a binary gripper, like tabletop
demos (sums of slow sinusoids for the 6 arm dims, -1/+1 gripper switching rarely)."""

from __future__ import annotations

import numpy as np
import pytest

from icwm.tokenizers import FastTokenizer, sliding_chunks


def smooth_sequences(n: int = 12, length: int = 200, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(length)[:, None] / 20.0
    out = []
    for _ in range(n):
        freq = rng.uniform(0.2, 1.0, (1, 6))
        phase = rng.uniform(0, 2 * np.pi, (1, 6))
        arm = rng.uniform(0.2, 0.8, (1, 6)) * np.sin(freq * t + phase)
        switch = rng.uniform(0.1, 0.4)
        gripper = np.where(np.sin(switch * t[:, 0] + phase[0, 0]) > 0, 1.0, -1.0)[:, None]
        out.append(np.concatenate([arm, gripper], axis=1))
    return out


@pytest.fixture(scope="session")
def train_chunks() -> np.ndarray:
    return sliding_chunks(smooth_sequences(seed=0), horizon=5, stride=1)


@pytest.fixture(scope="session")
def test_chunks() -> np.ndarray:
    return sliding_chunks(smooth_sequences(n=4, seed=1), horizon=5, stride=3)


@pytest.fixture(scope="session")
def fast_tok(train_chunks) -> FastTokenizer:
    return FastTokenizer.fit(train_chunks, vocab_size=512, scale=10.0)


@pytest.fixture(scope="session")
def actions_npz(tmp_path_factory):
    """An .npz of raw action sequences (one array per episode) for the CLI."""
    path = tmp_path_factory.mktemp("acts") / "actions.npz"
    np.savez(path, **{f"ep{i}": s for i, s in enumerate(smooth_sequences(n=6, length=120))})
    return path
