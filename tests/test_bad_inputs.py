"""Bad command lines: exit status 2, one line naming the bad value (and the valid choices
where there are any), never a traceback. In-process through ``cli.main``, on tiny inputs."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest

from icwm import cli

# {D}: a tiny dataset (1 demo, keypoints rendered at az 30, 64 px); {N}: a new directory;
# {T}: a fitted tokenizer; {A}: an .npz of actions; {X}: a directory that is not a dataset;
# {M}: {D} with a manifest that is a JSON list; {L}: {D} with a meta.json length "abc";
# {C}: a checkpoint whose manifest names a file outside it; {P}: a port in use.
CASES: list[tuple[str, tuple[str, ...]]] = [
    # data collect
    ("data collect --out {N} --tasks nosuch", ("'nosuch'", "reach_red_block", "suites")),
    ("data collect --out {N} --tasks ,", ("empty task spec", "reach, push")),
    ("data collect --out {N} --episodes -3", ("episodes", "-3")),
    ("data collect --out {N} --episodes abc", ("--episodes", "'abc'")),
    ("data collect --out {N} --distractors 99", ("distractors", "99")),
    ("data collect --out {N} --table-texture plaid", ("'plaid'", "default")),
    ("data collect --out {N} --layout ring", ("'ring'", "box, disc")),
    ("data collect --out {N} --link-scale 9", ("link_scale", "9")),
    ("data collect --out {N} --start-spread-m 0.5", ("start_spread_m", "0.5")),
    ("data collect --out {N} --max-steps 0", ("max_steps", "0")),
    (
        "data collect --out {D} --tasks reach_red_block --episodes 1 --distractors 2",
        ("distractors: 0 -> 2", "--overwrite"),
    ),
    # data render / probe / info / import-hdf5
    ("data render --path {D} --azimuths abc", ("'abc'", "heldout", "train")),
    ("data render --path {D} --azimuths 999", ("999", "[0, 360)")),
    ("data render --path {D} --azimuths 30,-30", ("-30", "[0, 360)")),
    ("data render --path {D} --image-size 32", ("image_size", "32", "[64, 224]")),
    ("data render --path {D} --elevation-deg 95", ("elevation_deg", "95")),
    ("data render --path {D} --distance -1", ("distance", "-1")),
    ("data render --path {D} --modes foo", ("'foo'", "both, rgb, keypoints")),
    ("data render --path {D} --workers -1", ("workers", "-1")),
    ("data render --path {X}", ("{X}", "not an icwm dataset")),
    ("data render --path {D} --tasks nosuch", ("'nosuch'", "reach_red_block")),
    (
        "data render --path {D} --azimuths 60 --modes keypoints --image-size 96",
        ("image_size: 64 -> 96", "--overwrite"),
    ),
    ("data probe --path {D} --strategy spiral", ("'spiral'", "random, xy, z, r")),
    ("data probe --path {D} --n-probes 0", ("n_probes", "0")),
    ("data probe --path {D} --task nosuch", ("'nosuch'", "reach_red_block")),
    ("data probe --path {X} --task reach_red_block", ("{X}", "not an icwm dataset")),
    ("data info --path {X}", ("{X}", "not an icwm dataset")),
    ("data info --path {M}", ("{M}/icwm_dataset.json", "JSON object", "list")),
    ("data info --path {L}", ("meta.json", "'length'", "'abc'")),
    ("data import-hdf5 --files {N}/none.hdf5 --out {N}", ("{N}/none.hdf5",)),
    # env
    ("env render --task nosuch --out {N}/g.png", ("'nosuch'", "reach_red_block")),
    ("env render --azimuths 400 --out {N}/g.png", ("400", "[0, 360)")),
    ("env render --image-size 1000 --out {N}/g.png", ("image_size", "1000")),
    ("env info --suite nosuch", ("'nosuch'", "pick_place")),
    # tokenizer
    ("tokenizer fit --out {N} --actions {N}/none.npz", ("{N}/none.npz", "no such file")),
    ("tokenizer fit --out {N} --kind vq --actions {A}", ("'vq'", "fast, binning")),
    ("tokenizer fit --out {N} --quantile 0.7 --actions {A}", ("quantile", "0.7")),
    ("tokenizer fit --out {N} --actions {A} --dataset {D}", ("exactly one of",)),
    ("tokenizer stats --tokenizer {N}/tok --actions {A}", ("{N}/tok", "does not exist")),
    # train
    (
        "train --preset cpu-small --data.path {D} --tokenizer {N}/tok --out {N}/run",
        ("{N}/tok", "does not exist"),
    ),
    (
        "train --preset cpu-small --data.path {X} --tokenizer {T} --out {N}/run",
        ("{X}", "not an icwm dataset"),
    ),
    (
        "train --preset cpu-small --data.path {D} --data.views 45 --tokenizer {T} --out {N}/r",
        ("azimuth 45", "stored azimuths"),
    ),
    ("train --preset cpu-small --steps 0 --tokenizer {T} --out {N}/r", ("steps", "0")),
    ("train --preset cpu-small --mixed-precision fp8 --tokenizer {T} --out {N}", ("fp8", "bf16")),
    ("train --preset cpu-small --model.variant big --tokenizer {T} --out {N}", ("big", "icwm")),
    ("train --preset huge", ("'huge'", "cpu-medium, cpu-small, paper")),
    ("train --preset", ("--preset needs a name",)),
    # eval / report
    ("eval --checkpoint {N}/nowhere --workers 1 --out {N}/r.jsonl", ("{N}/nowhere",)),
    ("eval --checkpoint {C} --workers 1 --out {N}/r.jsonl", ("outside the checkpoint", "..")),
    ("eval --policy expert --azimuths 999", ("999", "[0, 360)")),
    ("eval --policy expert --elevation-deg 95", ("elevation_deg", "95")),
    ("eval --policy expert --ablation foo", ("'foo'", "no_context", "false_context")),
    ("eval --policy expert --strategy spiral", ("'spiral'", "random, xy, z, r")),
    ("eval --policy expert --episodes 0", ("episodes", "0")),
    ("eval --policy expert --context-sampling sometimes", ("'sometimes'", "per_step")),
    ("eval --policy expert --suite nosuch --out {N}/r.jsonl", ("'nosuch'", "reach")),
    (
        "eval --policy expert --suite reach_red_block --episodes 60 --out {N}/r.jsonl",
        ("50 fixed initial states", "0..59"),
    ),
    ("report --results {N}/none.jsonl", ("{N}/none.jsonl", "not found")),
    # serve
    ("serve --port 99999", ("port", "99999", "[1, 65535]")),
    ("serve --port 0", ("port", "[1, 65535]")),
    ("serve --workers 0", ("workers", "0")),
    ("serve --log-level LOUD", ("'LOUD'", "DEBUG, INFO")),
    ("serve --policy robot", ("'robot'", "checkpoint, echo")),
    ("serve --checkpoint {N}/nowhere", ("{N}/nowhere", "does not exist")),
    ("serve --policy echo --geometry-clips pool", ("--geometry-clips", "--tcp-detector")),
    ("serve --geometry-reads all", ("'all'", "azimuth, view, camera")),
    ("serve --policy echo --geometry-outliers 3", ("--geometry-outliers", "--tcp-detector")),
    (
        "serve --policy echo --tcp-detector {N}/det --geometry-outliers -1",
        ("geometry_outliers", ">= 0", "-1"),
    ),
    (
        "eval --policy expert --geometry-outliers 3 --out {N}/r.jsonl",
        ("geometry_outliers", "ray_source='clips_geometry'"),
    ),
    (
        "run --preset science-geometry --eval.icwm-geo-outliers -1 --out {N}",
        ("icwm_geo_outliers", "-1", ">= 0"),
    ),
    (
        "run --preset science-geometry --train.tcp-detector-zoom 0.5 --out {N}",
        ("tcp_detector_zoom", "0.5", "> 1"),
    ),
    (
        "eval --policy expert --geometry-reads camera --out {N}/r.jsonl",
        ("geometry_reads", "ray_source='clips_geometry'"),
    ),
    ("serve --policy echo --host no-such-host.invalid --port 18765", ("no-such-host.invalid",)),
    ("serve --policy echo --port {P}", ("{P}", "cannot listen")),
    # pipeline, analyses, bench, the CLI itself
    ("run --preset tiny --data.azimuths 999 --out {N}", ("999", "[0, 360)")),
    ("run --preset nope", ("'nope'", "tiny")),
    ("quickstart --eval.episodes 0 --out {N}", ("episodes >= 1", "0")),
    ("quickstart --train.variants big --out {N}", ("'big'", "valid: mv, exp, exp_ray, icwm")),
    ("analyze identifiability --checkpoint {N}/nowhere", ("{N}/nowhere",)),
    ("bench latency --obs-mode depth", ("'depth'", "rgb, keypoints")),
    ("nope", ("'nope'", "data collect", "tokenizer fit")),
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from icwm.data.commands import CollectConfig, collect
    from icwm.data.rendering import RenderConfig, render

    root = tmp_path_factory.mktemp("bad_inputs")
    d = root / "ds"
    collect(CollectConfig(out=str(d), tasks="reach_red_block", episodes=1))
    render(RenderConfig(path=str(d), azimuths="30", image_size=64, modes="keypoints", workers=1))
    actions = root / "actions.npz"
    np.savez(actions, a=np.random.default_rng(0).uniform(-1, 1, (40, 7)))
    cli.main(["tokenizer", "fit", "--kind", "binning", "--n-bins", "8", "--actions",
              str(actions), "--out", str(root / "tok")])  # fmt: skip
    (root / "plain").mkdir()
    bad_manifest = root / "bad_manifest"
    shutil.copytree(d, bad_manifest)
    (bad_manifest / "icwm_dataset.json").write_text("[]")
    bad_length = root / "bad_length"
    shutil.copytree(d, bad_length)
    (meta_path,) = bad_length.glob("episodes/*/meta.json")
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "length": "abc"}))
    ckpt = root / "ckpt"
    ckpt.mkdir()
    (ckpt / "manifest.json").write_text(json.dumps({"../../etc/hostname": {"bytes": 1}}))
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    subs = dict(D=d, T=root / "tok", A=actions, X=root / "plain", M=bad_manifest, L=bad_length,
                C=ckpt, P=busy.getsockname()[1])  # fmt: skip
    yield root, {k: str(v) for k, v in subs.items()}
    busy.close()


def _fill(text: str, subs: dict[str, str]) -> str:
    for k, v in subs.items():
        text = text.replace("{" + k + "}", v)
    return text


def test_there_are_at_least_forty_cases():
    assert len(CASES) >= 40 and len({c for c, _ in CASES}) == len(CASES)


@pytest.mark.parametrize(("line", "expected"), CASES, ids=[c for c, _ in CASES])
def test_bad_command_line_is_one_clear_line(inputs, line, expected, capsys, monkeypatch):
    root, subs = inputs
    monkeypatch.delenv("ICWM_DEBUG", raising=False)
    new = root / f"new-{abs(hash(line))}"
    subs = {**subs, "N": str(new)}
    with pytest.raises(SystemExit) as exc:
        cli.main(_fill(line, subs).split())
    out, err = capsys.readouterr()
    assert exc.value.code == 2, (out, err)
    assert "Traceback" not in out + err
    errors = [ln for ln in err.splitlines() if ln.startswith("icwm") and "error:" in ln]
    assert len(errors) == 1, err
    for text in expected:
        assert _fill(text, subs) in errors[0], errors[0]
    if new.name.startswith("new-") and "--out {N}" in line and "collect" in line:
        assert not new.exists()  # nothing was created: checked before work


def test_debug_shows_the_traceback(inputs, monkeypatch):
    from icwm.errors import UserError

    argv = ["data", "collect", "--out", str(inputs[0] / "x"), "--episodes", "-3"]
    with pytest.raises(UserError, match="episodes must be >= 1"):
        cli.main([*argv, "--debug"])
    monkeypatch.setenv("ICWM_DEBUG", "1")
    with pytest.raises(UserError, match="episodes must be >= 1"):
        cli.main(argv)


def test_a_bug_keeps_its_traceback(monkeypatch):
    """Only input errors are shortened: any other exception (a bug) propagates."""
    import functools

    import icwm.envs.commands as env_commands

    @functools.wraps(env_commands.info)  # the same signature: cli.main accepts it
    def broken(cfg):
        raise KeyError("a bug in the project")

    monkeypatch.setattr(env_commands, "info", broken)
    with pytest.raises(KeyError, match="a bug in the project"):
        cli.main(["env", "info"])


def test_the_installed_command_exits_2_without_traceback(tmp_path):
    cmd = [sys.executable, "-m", "icwm", "data", "collect", "--out", str(tmp_path / "d"),
           "--episodes", "-3"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip() == (
        "icwm data collect: error: CollectConfig.episodes must be >= 1, got -3"
    )
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "ICWM_DEBUG": "1"})  # fmt: skip
    assert res.returncode == 1 and "Traceback" in res.stderr and "UserError" in res.stderr
