import json

import pytest

from icwm.eval.results import EpisodeRecord, ResultStore, azimuth_split, iter_records


def _rec(ep, success=True, model="icwm", az=45.0):
    return EpisodeRecord(
        model=model,
        suite="s",
        task="t",
        azimuth_deg=az,
        psi_key=f"az{az}",
        psi={},
        episode=ep,
        seed=7 + ep,
        success=success,
        steps=10,
    )


def test_append_read_roundtrip_and_split(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append(_rec(0))
    store.append(_rec(1, success=False))
    recs = store.records()
    assert [r.success for r in recs] == [True, False]
    assert recs[0] == _rec(0)
    assert azimuth_split(45) == "unseen" and azimuth_split(390) == "seen"
    assert azimuth_split(10) == "other"


def test_truncated_last_line_is_ignored_then_repaired(tmp_path):
    path = tmp_path / "r.jsonl"
    store = ResultStore(path)
    store.append(_rec(0))
    store.append(_rec(1))
    full = path.read_bytes()
    path.write_bytes(full[:-25])  # crash in the middle of writing episode 1
    assert [r.episode for r in store.records()] == [0]
    removed = store.repair()
    assert removed == len(full) - 25 - full.index(b"\n") - 1
    store.append(_rec(1))
    lines = path.read_text().splitlines()
    assert len(lines) == 2 and all(json.loads(x) for x in lines)
    assert store.repair() == 0


def test_duplicates_across_files_counted_once(tmp_path):
    a = ResultStore(tmp_path / "a.jsonl")
    a.append(_rec(0))
    a.append(_rec(0, model="mv"))
    recs = list(iter_records([a.path, a.path]))
    assert len(recs) == 2


def test_bad_line_names_file_and_line(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps({"model": "x"}) + "\n")
    with pytest.raises(ValueError, match=r"r\.jsonl:1: .*lacks"):
        list(iter_records([path]))
    with pytest.raises(FileNotFoundError, match="nope"):
        list(iter_records([tmp_path / "nope.jsonl"]))
