import re

import numpy as np
import pytest

from icwm import cli
from icwm.tokenizers import BinningTokenizer, FastTokenizer, load_tokenizer, sliding_chunks


def test_sliding_chunks_windows_and_errors():
    seq = np.arange(20.0).reshape(10, 2)
    chunks = sliding_chunks([seq, seq[:3]], horizon=4, stride=3)
    assert chunks.shape == (3, 4, 2)  # starts 0, 3, 6; the short sequence adds nothing
    assert np.array_equal(chunks[1], seq[3:7])
    with pytest.raises(ValueError, match="at least 5 steps"):
        sliding_chunks([seq[:3]], horizon=5)
    with pytest.raises(ValueError, match="disagree"):
        sliding_chunks([seq, np.zeros((10, 3))], horizon=2)


def test_fit_and_stats_commands(actions_npz, tmp_path, capsys):
    out = tmp_path / "fast"
    cli.main(
        [
            "tokenizer",
            "fit",
            "--actions",
            str(actions_npz),
            "--out",
            str(out),
            "--vocab-size",
            "256",
            "--chunk",
            "5",
        ]
    )
    tok = load_tokenizer(out)
    assert isinstance(tok, FastTokenizer) and tok.time_horizon == 5 and tok.action_dim == 7
    assert 47 < tok.vocab_size <= 256
    capsys.readouterr()
    cli.main(["tokenizer", "stats", "--tokenizer", str(out), "--actions", str(actions_npz)])
    text = capsys.readouterr().out
    rows = [re.split(r"\s{2,}", line.strip()) for line in text.splitlines()[1:]]
    stats = {row[0]: row[1] for row in rows if len(row) == 2}
    assert int(stats["chunks"]) == 6 * (120 - 4)
    assert 1 <= float(stats["tokens mean"]) <= float(stats["tokens max"]) < 35
    # rounding error, plus whatever clipping to the q01/q99 range took off
    chunks = sliding_chunks(list(np.load(actions_npz).values()), 5)
    low, high = np.asarray(tok.normalizer.low), np.asarray(tok.normalizer.high)
    clip_dist = np.maximum(low - chunks, chunks - high).clip(0).max()
    bound = 0.5 * np.sqrt(5) / tok.scale * tok.normalizer.half_range().max()
    assert 0 < float(stats["abs err max"]) <= bound + clip_dist + 1e-3
    assert 1.0 < float(stats["clipped values %"]) < 3.0  # q01/q99 clip ~2% of arm values
    assert stats["decode failures"] == "0"


def test_fit_binning_with_stride(actions_npz, tmp_path):
    out = tmp_path / "bins"
    cli.main(
        [
            "tokenizer",
            "fit",
            "--actions",
            str(actions_npz),
            "--out",
            str(out),
            "--kind",
            "binning",
            "--n-bins",
            "64",
            "--chunk",
            "4",
            "--stride",
            "2",
        ]
    )
    tok = load_tokenizer(out)
    assert isinstance(tok, BinningTokenizer) and tok.vocab_size == 64 and tok.time_horizon == 4


def test_quantile_zero_uses_min_max_and_clips_nothing(actions_npz, tmp_path, capsys):
    out = tmp_path / "minmax"
    cli.main(
        [
            "tokenizer",
            "fit",
            "--actions",
            str(actions_npz),
            "--out",
            str(out),
            "--vocab-size",
            "256",
            "--quantile",
            "0",
        ]
    )
    tok = load_tokenizer(out)
    chunks = sliding_chunks(list(np.load(actions_npz).values()), 5)
    assert np.allclose(tok.normalizer.low, chunks.min(axis=(0, 1)))
    assert "clipped values %  0\n" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="quantile"):
        cli.main(
            [
                "tokenizer",
                "fit",
                "--actions",
                str(actions_npz),
                "--out",
                str(out),
                "--quantile",
                "0.7",
            ]
        )


def test_bad_sources_are_named(actions_npz, tmp_path):
    with pytest.raises(SystemExit, match="exactly one of"):
        cli.main(["tokenizer", "fit", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="no such file"):
        cli.main(
            [
                "tokenizer",
                "fit",
                "--out",
                str(tmp_path / "x"),
                "--actions",
                str(tmp_path / "missing.npz"),
            ]
        )
    bad = tmp_path / "bad.npz"
    np.savez(bad, a=np.zeros(5))
    with pytest.raises(SystemExit, match=r"shape \(5,\)"):
        cli.main(["tokenizer", "fit", "--out", str(tmp_path / "x"), "--actions", str(bad)])
    with pytest.raises(SystemExit):
        cli.main(
            [
                "tokenizer",
                "fit",
                "--out",
                str(tmp_path / "x"),
                "--kind",
                "vq",
                "--actions",
                str(actions_npz),
            ]
        )


def test_yaw_azimuths_fit_the_chunks_a_camera_yaw_policy_predicts(tmp_path):
    """Chunk i is turned by minus azimuth i mod n; a tokenizer fit on the turned chunks
    spends fewer tokens on them than one fit on the world chunks (the BPE merges are the
    frame's), and only 7-dim actions can be turned."""
    from icwm.geometry import actions_about_z
    from icwm.tokenizers.commands import FitConfig, fit, measure, yaw_frame_chunks

    rng = np.random.default_rng(0)
    chunks = rng.uniform(-0.5, 0.5, (6, 5, 7))
    turned = yaw_frame_chunks(chunks, (90.0, 180.0))
    np.testing.assert_allclose(turned[0], actions_about_z(chunks[0], -np.pi / 2), atol=1e-6)
    np.testing.assert_allclose(turned[3], actions_about_z(chunks[3], -np.pi), atol=1e-6)
    with pytest.raises(ValueError, match="7-dim"):
        yaw_frame_chunks(np.zeros((2, 5, 6)), (90.0,))

    seqs = []  # reach-like demos: a steady move along one of four world directions
    for i in range(300):
        a = np.zeros((8, 7))
        a[:, i % 4 // 2] = 0.6 * (1 if i % 2 else -1) + rng.normal(0, 0.01, 8)
        a[:, 6] = -1.0
        seqs.append(a)
    np.savez(tmp_path / "a.npz", **{f"s{i}": s for i, s in enumerate(seqs)})
    azimuths = (30.0, 60.0, 120.0, 240.0, 300.0)
    common = dict(actions=tmp_path / "a.npz", vocab_size=64, scale=3.0, normalize="unit")
    fit(FitConfig(out=tmp_path / "world", **common))
    fit(FitConfig(out=tmp_path / "yaw", yaw_azimuths=azimuths, **common))
    target = yaw_frame_chunks(sliding_chunks(seqs, 5), azimuths)
    world = measure(load_tokenizer(tmp_path / "world"), target)["tokens mean"]
    yaw = measure(load_tokenizer(tmp_path / "yaw"), target)["tokens mean"]
    assert yaw < world
