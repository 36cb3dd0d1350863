"""icwm analyze config-change end to end, and the change detector on real probe pools."""

import numpy as np

from icwm import cli
from icwm.analysis.change_detector import ChangeDetector
from icwm.envs.psi import SystemConfig
from icwm.envs.tabletop import TabletopConfig, TabletopEnv
from support.evalkit import csv_rows


def test_detector_is_quiet_under_the_same_view_and_fires_after_a_move(tiny_runs):
    from icwm.policy.loading import load_policy

    policy = load_policy(tiny_runs["icwm"])
    psi = SystemConfig().with_azimuth(60)
    env = TabletopEnv(TabletopConfig(task="reach_red_block", obs_mode="keypoints", psi=psi))
    env.reset(init_state=0)
    rng = np.random.default_rng(0)
    det = ChangeDetector.fit(policy, policy.probe(env, n_probes=20, rng=rng), patience=1)
    same = policy.probe(env, n_probes=10, rng=rng)  # fresh clips, same camera
    env.set_camera(psi.rotated(90).camera)
    moved = policy.probe(env, n_probes=10, rng=rng)
    env.close()

    def scores(pool):
        clips = zip(pool.start_obs, pool.actions, pool.end_obs, strict=True)
        return [det.residual(policy, s, a, e) for s, a, e in clips]

    quiet, loud = np.array(scores(same)), np.array(scores(moved))
    assert (quiet > det.threshold).mean() <= 0.2  # few false alarms per clip
    assert (loud > det.threshold).mean() >= 0.8  # a 90-degree move is seen on most clips
    assert np.median(loud) > 5 * np.median(quiet)


def test_config_change_end_to_end(tiny_runs, tmp_path):
    out = tmp_path / "an"
    argv = ["analyze", "config-change", "--icwm", tiny_runs["icwm"], "--mv", tiny_runs["mv"],
            "--out-dir", str(out), "--change-step", "5", "--reprobe-delays", "0", "5",
            "--eval.suite", "reach_red_block", "--eval.azimuths", "60", "--eval.episodes", "1",
            "--eval.max-steps", "20", "--eval.n-probes", "6"]  # fmt: skip
    cli.main(argv)
    lines = (out / "config_change.jsonl").read_text().splitlines()
    rows = csv_rows(out / "config_change_summary.csv")
    names = [(r["model"], r["condition"]) for r in rows]
    assert names == [("ICWM", "no change"), ("ICWM", "keep pool"), ("ICWM", "re-probe +0"),
                     ("ICWM", "re-probe +5"), ("ICWM", "detector"), ("MV", "no change"),
                     ("MV", "keep pool")]  # fmt: skip
    assert len(lines) == 7 and all(int(r["trials"]) == 1 for r in rows)
    import json

    recs = {(r["model"], r["condition"]): r for r in map(json.loads, lines)}
    for key, r in recs.items():
        assert 0 < r["steps"] <= 20
        if r["success"] and r["steps"] <= 5:
            continue  # solved before the camera moved
        if key[1] == "no change":
            assert r["changed_at"] is None and r["reprobes"] == []
        else:
            assert r["changed_at"] == 5  # chunk boundary at step 5 (chunk 5)
        if key == ("ICWM", "re-probe +0"):
            assert r["reprobes"] == [5]
        if key == ("ICWM", "re-probe +5") and r["steps"] > 10:
            assert r["reprobes"] == [10]
        if key[0] == "MV" or key[1] == "keep pool":
            assert r["reprobes"] == []
    assert "configuration change" in (out / "analysis_config_change.md").read_text()
    cli.main(argv)  # resume: nothing is run twice
    assert len((out / "config_change.jsonl").read_text().splitlines()) == 7
