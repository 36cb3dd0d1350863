"""EvalConfig.backend: frozen, picklable backend configs that tyro shows as subcommands,
and the converter that keeps the old 'module:Class' strings and ICWM_LIBERO_* variables
working for one release."""

import dataclasses
import pickle
import typing
import warnings

import pytest
import tyro

from icwm.envs.libero.camera import IMAGE_CONVENTIONS
from icwm.envs.psi import SystemConfig
from icwm.eval.backend import Perturbation, PerturbedBackend, PluginBackend, TabletopBackend
from icwm.eval.backend_choice import backend_from_spec, backend_key, normalize_backend
from icwm.eval.config import EvalConfig
from icwm.eval.libero_backend import LiberoBackend

EXPERT = {"policy": "expert"}
CONFIGS = [
    TabletopBackend(),
    TabletopBackend("disc"),
    PerturbedBackend(TabletopBackend("disc"), Perturbation(distractors=2, link_scale=0.9)),
    LiberoBackend(wait_steps=3, render_size=256, wrist_camera=True),
    PluginBackend("icwm_eval_fakes:FakeBackend"),
]


@pytest.fixture(autouse=True)
def no_libero_env_vars(monkeypatch):
    for var in ("WAIT_STEPS", "RENDER_SIZE", "IMAGE_CONVENTION", "WRIST", "LAZY"):
        monkeypatch.delenv(f"ICWM_LIBERO_{var}", raising=False)


@pytest.mark.parametrize("backend", CONFIGS, ids=lambda b: type(b).__name__)
def test_configs_are_frozen_and_travel_to_workers_by_pickle(backend):
    cfg = EvalConfig(backend=backend, **EXPERT)
    again = pickle.loads(pickle.dumps(cfg))  # what the process pool and Ray send
    assert again.backend == backend and type(again.backend) is type(backend)
    with pytest.raises(AttributeError):
        backend.x = 1  # frozen dataclass: no new attributes, no changes
    assert EvalConfig(**EXPERT).backend == TabletopBackend("box")  # the default


def test_the_config_builds_its_env_with_its_settings():
    psi = SystemConfig().with_azimuth(60)
    env = TabletopBackend("disc").build().make_env("reach_red_block", psi, "keypoints", 64)
    try:
        assert env.cfg.layout == "disc" and env.psi.camera.azimuth_deg == 60
    finally:
        env.close()
    p = PerturbedBackend(TabletopBackend("disc"), Perturbation(distractors=2))
    env = p.build().make_env("reach_red_block", psi, "keypoints", 64)
    try:
        assert env.cfg.layout == "disc" and env.cfg.distractors == 2
    finally:
        env.close()
    lib = LiberoBackend(wait_steps=3, render_size=256, image_convention="upright")
    c = lib.env_config("libero_spatial:0", psi, "rgb", 128)  # the LiberoConfig it builds
    assert (c.settle_steps, c.render_size, c.image_size) == (3, 256, 128)
    assert c.image_convention == "upright" and not c.wrist_camera and c.lazy_images


def test_bad_settings_name_the_valid_choices():
    with pytest.raises(ValueError, match="valid: box, disc"):
        TabletopBackend("ring")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="valid: rot180, upright, raw"):
        LiberoBackend(image_convention="flipped")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="module:Class"):
        PluginBackend("no_colon")
    with pytest.raises(ValueError, match="TabletopBackend, PerturbedBackend, LiberoBackend"):
        EvalConfig(backend=42, **EXPERT)  # type: ignore[arg-type]
    choices = typing.get_args(typing.get_type_hints(LiberoBackend)["image_convention"])
    assert set(choices) == set(IMAGE_CONVENTIONS)  # the Literal lists the env's conventions


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("icwm.eval.backend:TabletopBackend", TabletopBackend()),
        ("icwm.eval.backend:TabletopDiscBackend", TabletopBackend("disc")),
        ("icwm.eval.libero_backend:LiberoBackend", LiberoBackend()),
        (
            "icwm.analysis.backends:Perturbed__d10__tdefault__ls1__sp0",
            PerturbedBackend(perturbation=Perturbation(distractors=10)),
        ),
        ("my_pkg.sim:MyBackend", PluginBackend("my_pkg.sim:MyBackend")),
    ],
)
def test_old_strings_convert_with_a_deprecation_message(spec, expected):
    with pytest.warns(FutureWarning, match="deprecated.*use "):
        cfg = EvalConfig(backend=spec, **EXPERT)  # type: ignore[arg-type]
    assert cfg.backend == expected and cfg.backend_spec == ""
    with pytest.warns(FutureWarning):
        assert backend_from_spec(spec) == expected
    # Pipeline stage hashes record the old string, so earlier runs' eval stages stay done.
    assert backend_key(expected) == spec
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # converted once: replace() does not warn again
        assert dataclasses.replace(cfg, seed=8).backend == expected
    with pytest.raises(ValueError, match="'module:Class'"):
        normalize_backend("TabletopBackend")


def test_new_settings_get_their_own_stage_hash_key():
    key = backend_key(LiberoBackend(render_size=256))
    assert key["type"] == "LiberoBackend" and key["render_size"] == 256
    assert backend_key(LiberoBackend(render_size=256)) != backend_key(LiberoBackend())
    disc = backend_key(PerturbedBackend(TabletopBackend("disc"), Perturbation(distractors=2)))
    assert disc["type"] == "PerturbedBackend" and disc["base"] == {"layout": "disc"}


def test_the_old_disc_class_name_is_a_deprecated_alias():
    from icwm.eval.backend import TabletopDiscBackend

    with pytest.warns(FutureWarning, match='TabletopBackend\\(layout="disc"\\)'):
        assert TabletopDiscBackend() == TabletopBackend("disc")


def test_the_cli_shows_subcommands_and_keeps_the_old_flag(capsys):
    def parse(*args):
        return tyro.cli(EvalConfig, args=["--policy", "expert", *args])

    assert parse().backend == TabletopBackend()
    assert parse("backend:tabletop", "--backend.layout", "disc").backend == TabletopBackend("disc")
    got = parse("backend:perturbed", "--backend.perturbation.distractors", "4",
                "--backend.base.layout", "disc").backend  # fmt: skip
    assert got == PerturbedBackend(TabletopBackend("disc"), Perturbation(distractors=4))
    got = parse("backend:libero", "--backend.wait-steps", "0", "--backend.render-size", "256")
    assert got.backend == LiberoBackend(wait_steps=0, render_size=256)
    with pytest.warns(FutureWarning, match="backend:tabletop --backend.layout disc"):
        old = parse("--backend", "icwm.eval.backend:TabletopDiscBackend")
    assert old.backend == TabletopBackend("disc")
    with pytest.raises(SystemExit):
        parse("--help")
    out = capsys.readouterr().out
    for sub in ("backend:tabletop", "backend:perturbed", "backend:libero", "backend:plugin"):
        assert sub in out


def test_libero_env_vars_fill_the_defaults_with_a_warning(monkeypatch):
    monkeypatch.setenv("ICWM_LIBERO_WAIT_STEPS", "4")
    monkeypatch.setenv("ICWM_LIBERO_WRIST", "1")
    with pytest.warns(FutureWarning, match="--backend.wait-steps 4"):
        cfg = EvalConfig(backend=LiberoBackend(), **EXPERT)
    assert cfg.backend == LiberoBackend(wait_steps=4, wrist_camera=True)
    with pytest.warns(FutureWarning):  # the old string reads them too
        old = EvalConfig(backend="icwm.eval.libero_backend:LiberoBackend", **EXPERT)  # type: ignore[arg-type]
    assert old.backend == cfg.backend
    with pytest.warns(FutureWarning):  # a field set explicitly wins over the variable
        assert EvalConfig(backend=LiberoBackend(wait_steps=7), **EXPERT).backend.wait_steps == 7
    monkeypatch.setenv("ICWM_LIBERO_WAIT_STEPS", "ten")
    with pytest.raises(ValueError, match="ICWM_LIBERO_WAIT_STEPS='ten'"):
        EvalConfig(backend=LiberoBackend(), **EXPERT)
    monkeypatch.delenv("ICWM_LIBERO_WAIT_STEPS")
    monkeypatch.delenv("ICWM_LIBERO_WRIST")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no variables, no warning
        assert EvalConfig(backend=LiberoBackend(), **EXPERT).backend == LiberoBackend()
