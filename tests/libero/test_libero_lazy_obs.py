"""Lazily rendered LIBERO observations: the same images as eager rendering, only the ones
read are rendered, and a stale read is an error rather than a wrong frame."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO extra not installed (pip install -e '.[libero]')")
pytest.importorskip("robosuite", reason="LIBERO extra not installed (robosuite missing)")

from icwm.envs import make_env  # noqa: E402
from icwm.envs.lazy_obs import LazyObs, materialize  # noqa: E402
from icwm.envs.probing import run_probe  # noqa: E402

pytestmark = pytest.mark.libero
MOVE = np.array([0.5, 0, 0, 0, 0, 0, -1.0])


@pytest.fixture(scope="module")
def env():
    e = make_env("libero", task="libero_spatial:0", image_size=48, render_size=48)
    yield e
    e.close()


def _eager(env):
    env.cfg = dataclasses.replace(env.cfg, lazy_images=False)


def _lazy(env):
    env.cfg = dataclasses.replace(env.cfg, lazy_images=True)


def test_lazy_images_match_eager_ones_and_stale_reads_fail(env):
    # From one saved state (two resets to the same init state differ by ~1e-4 in LIBERO).
    env.reset(init_state=0)
    state = env.get_state()
    _eager(env)
    env.set_state(state)
    eager = env.step(MOVE)[0]
    assert isinstance(eager, dict) and set(eager) == {"image", "wrist_image", "proprio"}
    _lazy(env)
    env.set_state(state)
    obs = env.step(MOVE)[0]
    assert isinstance(obs, LazyObs) and set(obs) == set(eager) and obs.rendered() == ()
    np.testing.assert_array_equal(obs["proprio"], eager["proprio"])
    np.testing.assert_array_equal(obs["image"], eager["image"])
    assert obs.rendered() == ("image",)  # the wrist camera was never rendered
    env.step(MOVE)
    np.testing.assert_array_equal(obs["image"], eager["image"])  # already rendered: kept
    with pytest.raises(RuntimeError, match="'wrist_image' read after the env moved on"):
        obs["wrist_image"]
    plain = materialize(env.observe())
    assert isinstance(plain, dict) and plain["wrist_image"].shape == (48, 48, 3)


def test_probing_a_lazy_env_records_the_same_clips(env):
    pools = []
    env.reset(init_state=2)
    state = env.get_state()
    for mode in (_eager, _lazy):
        mode(env)
        env.set_state(state)
        clips = run_probe(env, n_probes=3, strategy="random", rng=np.random.default_rng(5))
        pools.append(clips)
    for (s0, a0, e0), (s1, a1, e1) in zip(*pools, strict=True):
        assert isinstance(s1, dict) and isinstance(e1, dict)
        np.testing.assert_array_equal(a0, a1)
        for key in ("image", "wrist_image", "proprio"):
            np.testing.assert_array_equal(s0[key], s1[key])
            np.testing.assert_array_equal(e0[key], e1[key])
    _eager(env)


def test_backend_renders_what_the_policy_reads_and_reuses_the_scene():
    from icwm.envs.interface import Env
    from icwm.envs.psi import CameraConfig, SystemConfig
    from icwm.eval.libero_backend import LiberoBackend

    backend = LiberoBackend()
    a = backend.make_env("libero_spatial:0", SystemConfig(camera=CameraConfig(30.0)), "rgb", 32)
    obs, _ = a.reset(init_state=0)
    assert isinstance(a, Env)  # the declared env interface (icwm.envs.interface)
    assert isinstance(obs, LazyObs) and set(obs) == {"image", "proprio"}  # no wrist camera
    assert obs["image"].shape == (32, 32, 3) and a.cfg.render_size == 32  # no resize
    first = obs["image"]
    a.close()  # the harness closes the env when the viewpoint changes: a no-op here
    b = backend.make_env("libero_spatial:0", SystemConfig(camera=CameraConfig(135.0)), "rgb", 32)
    assert b is a and b.psi.camera.azimuth_deg == 135.0  # re-aimed, not rebuilt
    assert np.abs(b.reset(init_state=0)[0]["image"].astype(int) - first).mean() > 5.0
