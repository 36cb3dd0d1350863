"""icwm analyze semantic / morphology end to end, and the perturbed backend."""

import pickle

import pytest

from icwm import cli
from icwm.analysis import backends as analysis_backends
from icwm.analysis.backends import Perturbation, PerturbedBackend, perturbed_backend
from icwm.envs.psi import SystemConfig
from icwm.eval.harness import load_backend
from icwm.eval.results import ResultStore
from support.evalkit import TINY_EVAL, csv_rows


def test_perturbed_backend_builds_the_named_scene():
    cfg = perturbed_backend(distractors=3, table_texture="unseen_dark", link_scale=0.8,
                            spacer_m=0.04)  # fmt: skip
    assert cfg == PerturbedBackend(perturbation=Perturbation(3, "unseen_dark", 0.8, 0.04))
    backend = pickle.loads(pickle.dumps(cfg)).build()  # what every worker process receives
    env = backend.make_env("reach_red_block", SystemConfig().with_azimuth(45), "keypoints", 64)
    assert env.psi.morphology.link_scale == 0.8 and env.psi.morphology.spacer_m == 0.04
    assert env.psi.camera.azimuth_deg == 45 and env.cfg.distractors == 3
    assert env.cfg.table_texture == "unseen_dark" and env.cfg.layout == "box"
    obs, _ = env.reset(init_state=0)
    assert obs["keypoints"].shape == (9, 2)
    env.close()
    with pytest.raises(ValueError, match="table_texture"):
        perturbed_backend(table_texture="marble")


def test_the_old_perturbed_class_names_still_work_with_a_warning():
    name = Perturbation(3, "unseen_dark", 0.8, 0.04).name
    assert name == "Perturbed__d3__tunseen_dark__ls0.8__sp0.04"
    with pytest.warns(FutureWarning, match="PerturbedBackend"):
        backend = load_backend(f"icwm.analysis.backends:{name}")
    assert backend == perturbed_backend(distractors=3, table_texture="unseen_dark",
                                        link_scale=0.8, spacer_m=0.04)  # fmt: skip
    with pytest.warns(FutureWarning, match="deprecated"):
        factory = getattr(analysis_backends, name)
    assert factory() == backend
    with pytest.raises(ValueError, match="Perturbed__nonsense' cannot be loaded"):  # UserError
        load_backend("icwm.analysis.backends:Perturbed__nonsense")


def _by_label(out):
    recs = ResultStore(out / "results.jsonl").records()
    assert all(r.error is None for r in recs), [r.error for r in recs if r.error]
    labels = {}
    for r in recs:
        labels.setdefault(r.model, []).append(r)
    return labels


def test_semantic_end_to_end(tiny_runs, tmp_path):
    out = tmp_path / "an"
    cli.main(["analyze", "semantic", "--icwm", tiny_runs["icwm"], "--mv", tiny_runs["mv"],
              "--out-dir", str(out), "--distractors", "4", "--textures", "unseen_gradient",
              *TINY_EVAL])  # fmt: skip
    labels = _by_label(out)
    conds = ["clean", "4 distractors", "texture unseen_gradient"]
    assert sorted(labels) == sorted(f"{m}@{c}" for m in ("mv", "icwm") for c in conds)
    rows = csv_rows(out / "semantic_success.csv")
    assert len(rows) == 6 and all(int(r["trials"]) == 2 for r in rows)
    for r in rows:
        recs = labels[f"{r['model'].lower()}@{r['condition']}"]
        assert int(r["successes"]) == sum(x.success for x in recs)
    md = (out / "analysis_semantic.md").read_text()
    assert "keypoints" in md and "| ICWM |" in md and "texture unseen_gradient" in md


def test_morphology_end_to_end(tiny_runs, tmp_path):
    out = tmp_path / "an"
    cli.main(["analyze", "morphology", "--icwm", tiny_runs["icwm"], "--out-dir", str(out),
              "--link-scales", "1.0", "0.8", "--spacers-mm", "40", *TINY_EVAL])  # fmt: skip
    labels = _by_label(out)
    # spacer 0 mm is the nominal arm: not evaluated a second time under another label.
    assert sorted(labels) == ["icwm@links 100%", "icwm@links 80%", "icwm@spacer 40 mm"]
    links = csv_rows(out / "morphology_links.csv")
    spacers = csv_rows(out / "morphology_spacers.csv")
    assert [r["condition"] for r in links] == ["links 100%", "links 80%"]
    assert [r["condition"] for r in spacers] == ["spacer 0 mm", "spacer 40 mm"]
    assert spacers[0]["successes"] == links[0]["successes"]
    assert (out / "morphology.png").stat().st_size > 1000
    assert "Flange spacers" in (out / "analysis_morphology.md").read_text()
