import numpy as np
import pytest

from icwm.envs import make_env
from icwm.envs.camera import project, to_pixels
from icwm.envs.psi import CameraConfig, Morphology, SystemConfig, camera_rig
from icwm.envs.scene import OBJECT_NAMES
from icwm.envs.tabletop import N_KEYPOINTS, PROPRIO_DIM, TabletopConfig, TabletopEnv
from icwm.envs.tasks import init_states


@pytest.fixture(scope="module")
def env():
    e = make_env(task="reach_red_block", image_size=96)
    yield e
    e.close()


def _red_centroid(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    mask = (r > 150) & (g < 80) & (b < 80)
    assert mask.sum() > 3, "red block not visible"
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), rows.mean()])


def _put_red_block(env, xy):
    env.reset(seed=1)
    a = env._free_adr["red_block"]
    env.data.qpos[a : a + 3] = [xy[0], xy[1], 0.0225]
    import mujoco

    mujoco.mj_forward(env.model, env.data)


def test_lookat_projects_to_centre_from_every_azimuth(env):
    _put_red_block(env, (0.0, 0.0))
    rig = camera_rig("all")
    imgs = env.render_views(rig)
    assert imgs.shape == (14, 96, 96, 3) and imgs.dtype == np.uint8
    for psi, img in zip(rig, imgs, strict=True):
        assert np.allclose(project(psi.camera, np.zeros(3)), 0.0, atol=1e-9)
        # The block's top-centre region sits at the lookat: rendered within 3 px of centre.
        c = _red_centroid(img)
        assert np.linalg.norm(c - 47.5) < 4.0, (psi.camera.azimuth_deg, c)


def test_keypoints_match_rendered_pixels(env):
    _put_red_block(env, (0.08, -0.1))
    for psi in camera_rig("30,135,255"):
        img = env.render_views([psi])[0]
        kp = env.render_views([psi], mode="keypoints")[0]
        assert kp.shape == (N_KEYPOINTS, 2)
        red = 1 + OBJECT_NAMES.index("red_block")
        assert np.linalg.norm(to_pixels(kp[red], 96) - _red_centroid(img)) < 3.0


def test_azimuth_plus_180_mirrors():
    cam = CameraConfig(azimuth_deg=60.0)
    opposite = CameraConfig(azimuth_deg=240.0)
    a = np.radians(60.0)
    right = np.array([np.sin(a), -np.cos(a), 0.0])  # horizontal, across the view
    for t in (0.05, 0.1, -0.07):
        u1 = project(cam, t * right)
        u2 = project(opposite, t * right)
        assert abs(u1[0]) > 0.02
        np.testing.assert_allclose(u2[0], -u1[0], atol=1e-9)
        np.testing.assert_allclose(u2[1], u1[1], atol=1e-9)


def test_replay_is_deterministic():
    env = make_env(task="put_red_block_on_plate", image_size=64, wrist_camera=True)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(12, 7))
    env.reset(seed=5)
    for a in actions[:4]:
        env.step(a)
    state = env.get_state()
    first = [env.step(a)[0] for a in actions[4:]]
    env.reset(seed=99)
    env.set_state(state)
    second = [env.step(a)[0] for a in actions[4:]]
    for o1, o2 in zip(first, second, strict=True):
        np.testing.assert_array_equal(o1["image"], o2["image"])
        np.testing.assert_array_equal(o1["wrist_image"], o2["wrist_image"])
        np.testing.assert_array_equal(o1["proprio"], o2["proprio"])
    env.close()


def test_reset_layouts_and_init_states():
    env = make_env(task="reach_blue_cylinder", obs_mode="keypoints")
    seeds = init_states("reach_blue_cylinder")
    assert len(seeds) == 50 and len(set(seeds)) == 50
    o1, _ = env.reset(init_state=3)
    o2, _ = env.reset(seed=seeds[3])
    o3, _ = env.reset(seed=seeds[4])
    np.testing.assert_array_equal(o1["keypoints"], o2["keypoints"])
    assert not np.allclose(o1["keypoints"], o3["keypoints"])
    assert o1["keypoints"].shape == (N_KEYPOINTS, 2) and o1["keypoints"].dtype == np.float32
    assert o1["proprio"].shape == (PROPRIO_DIM,)
    with pytest.raises(ValueError, match="init_state"):
        env.reset(init_state=50)


def test_start_spread_moves_only_the_start_tcp():
    home = TabletopEnv(TabletopConfig(task="reach_red_block", obs_mode="keypoints"))
    spread = TabletopEnv(
        TabletopConfig(task="reach_red_block", obs_mode="keypoints", start_spread_m=0.1)
    )
    offsets = []
    for seed in range(6):
        a, _ = home.reset(seed=seed)
        b, _ = spread.reset(seed=seed)
        np.testing.assert_allclose(a["keypoints"][1:], b["keypoints"][1:], atol=1e-3)  # objects
        offsets.append(spread.tcp_pos() - home.tcp_pos())
    offsets = np.array(offsets)
    assert np.abs(offsets[:, :2]).max() <= 0.1 + 0.01 and np.abs(offsets[:, 2]).max() <= 0.045
    assert np.linalg.norm(offsets[:, :2], axis=1).mean() > 0.03  # really spread
    with pytest.raises(ValueError, match="start_spread_m"):
        TabletopConfig(task="reach_red_block", start_spread_m=0.5)


def test_actions_move_the_tcp_in_the_base_frame():
    env = make_env(task="reach_red_block", obs_mode="keypoints")
    env.reset(seed=0)
    p0 = env.ee_pose()[:3]
    for _ in range(4):
        env.step([0.5, 0, 0, 0, 0, 0, -1])
    for _ in range(6):
        env.step([0, 0, 0, 0, 0, 0, -1])
    moved = env.ee_pose()[:3] - p0
    np.testing.assert_allclose(moved, [4 * 0.025, 0, 0], atol=0.004)
    yaw0 = env.proprio()[5]
    for _ in range(3):
        env.step([0, 0, 0, 0, 0, 0.4, -1])
    for _ in range(6):
        env.step([0, 0, 0, 0, 0, 0, -1])
    assert abs(env.proprio()[5] - yaw0 - 0.6) < 0.03


def test_link_scale_changes_kinematics():
    q = np.array([0.3, 0.4, 1.5, 1.2, 0.1, 0.2])
    envs = [
        make_env(task="reach_red_block", obs_mode="keypoints", psi=SystemConfig(morphology=m))
        for m in (Morphology(), Morphology(link_scale=0.7), Morphology(spacer_m=0.04))
    ]
    fk = [e.controller.fk(q)[0] for e in envs]
    assert np.linalg.norm(fk[0] - fk[1]) > 0.05
    # A spacer leaves the nominal (controller) kinematics alone but moves the real TCP.
    np.testing.assert_allclose(fk[0], fk[2], atol=1e-9)
    for e in (envs[0], envs[2]):
        e.reset(seed=0)
    np.testing.assert_allclose(envs[0].ee_pose(), envs[2].ee_pose(), atol=2e-3)
    gap = envs[0].tcp_pos() - envs[2].tcp_pos()
    np.testing.assert_allclose(gap, [0, 0, 0.04], atol=3e-3)
    lo0, hi0 = envs[0].workspace_bounds()
    lo1, hi1 = envs[1].workspace_bounds()
    assert np.all(lo0 < hi0) and not np.allclose(hi0, hi1)


def test_bad_input_names_the_problem(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        env.step([0, 0, np.nan, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="reach_red_block"):
        TabletopConfig(task="fly")
    with pytest.raises(ValueError, match="keypoints"):
        TabletopConfig(task="reach_red_block", obs_mode="depth")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unseen_dark"):
        TabletopConfig(task="reach_red_block", table_texture="marble")
    with pytest.raises(ValueError, match="image_size"):
        TabletopConfig(task="reach_red_block", image_size=16)
    with pytest.raises(ValueError, match="tabletop"):
        make_env("gym")
    with pytest.raises(ValueError, match="shape"):
        env.set_state(np.zeros(3))


def test_set_camera_moves_view_without_rebuild(env):
    env.reset(seed=0)
    model = env.model
    img0 = env._obs()["image"]
    env.set_camera(CameraConfig(azimuth_deg=300.0))
    assert env.model is model and env.psi.camera.azimuth_deg == 300.0
    assert not np.array_equal(img0, env._obs()["image"])
    env.set_camera(CameraConfig())


def test_reach_expert_succeeds():
    from icwm.envs.experts import expert_for

    env = TabletopEnv(TabletopConfig(task="reach_yellow_cylinder", obs_mode="keypoints"))
    ex = expert_for(env)
    wins = 0
    for seed in range(10):
        env.reset(seed=seed)
        ex.reset()
        for _ in range(env.max_steps):
            _, _, term, trunc, info = env.step(ex.act(env))
            if term or trunc:
                break
        wins += info["success"]
    assert wins >= 10


@pytest.mark.parametrize("obs_mode", ["rgb", "keypoints"])
def test_step_observation_matches_the_state(obs_mode):
    # mj_step leaves xpos & co. one substep behind the state; step must re-sync them, so
    # the live observation equals the one rendered after set_state of the same state
    # (what the multi-view replay renders), and reset's too. Moving fast makes a stale
    # frame differ by several mm.
    env = make_env(
        task="push_red_block_to_orange_zone", image_size=64, obs_mode=obs_mode, wrist_camera=True
    )
    obs, _ = env.reset(seed=3)
    actions = [[1, 0, -1, 0, 0, 1, 1], [-1, 1, 0, 0, 0, -1, -1], [0, -1, 1, 1, 0, 0, 1]]
    for i, a in enumerate([None, *actions]):
        if a is not None:
            obs = env.step(np.array(a, dtype=float))[0]
        live_ee, live_tcp, live_objs = env.ee_pose(), env.tcp_pos(), env.object_poses()
        env.set_state(env.get_state())
        again = env.observe()
        assert obs.keys() == again.keys()
        for k in obs:
            np.testing.assert_array_equal(obs[k], again[k], err_msg=f"{k} after step {i}")
        np.testing.assert_allclose(env.ee_pose(), live_ee, atol=1e-12)
        np.testing.assert_allclose(env.tcp_pos(), live_tcp, atol=1e-12)
        for n, p in live_objs.items():
            np.testing.assert_allclose(env.object_poses()[n], p, atol=1e-12)
    env.close()


def test_disc_layout_places_objects_around_the_home_tcp_and_reach_still_works():
    from icwm.data.commands import run_expert
    from icwm.envs.scene import OBJECTS
    from icwm.envs.tasks import DISC_CENTRE, DISC_RADIUS, get_task, sample_layout

    spec = get_task("reach_red_block")
    angles = []
    for seed in range(20):
        layout = sample_layout(spec, np.random.default_rng(seed), shape="disc")
        for o in OBJECTS:
            kind = "free" if o.kind in ("block", "cylinder") else "static"
            r = np.linalg.norm(layout.xy[o.name] - DISC_CENTRE)
            assert r <= DISC_RADIUS[kind], (o.name, r)
            if kind == "free":
                d = layout.xy[o.name] - DISC_CENTRE
                angles.append(np.arctan2(d[1], d[0]))
    # every direction around the TCP occurs (the box layout has no object behind the TCP)
    assert np.histogram(angles, bins=4, range=(-np.pi, np.pi))[0].min() >= 8
    env = TabletopEnv(TabletopConfig(task="reach_red_block", obs_mode="keypoints", layout="disc"))
    assert all(run_expert(env, seed)[3] for seed in range(5))
    with pytest.raises(ValueError, match="valid: box, disc"):
        TabletopConfig(task="reach_red_block", layout="ring")


def test_lazy_images_render_on_read_the_same_frames_and_refuse_a_stale_read():
    from icwm.envs.lazy_obs import LazyObs

    psi = SystemConfig().with_azimuth(135)
    eager = TabletopEnv(TabletopConfig(task="reach_red_block", image_size=64, psi=psi,
                                       wrist_camera=True))  # fmt: skip
    lazy = TabletopEnv(TabletopConfig(task="reach_red_block", image_size=64, psi=psi,
                                      wrist_camera=True, lazy_images=True))  # fmt: skip
    renders = []
    for name in ("render", "render_named"):
        orig = getattr(lazy._views, name)
        setattr(lazy._views, name, lambda *a, _f=orig, **k: renders.append(1) or _f(*a, **k))
    a, _ = eager.reset(init_state=2)
    b, _ = lazy.reset(init_state=2)
    assert isinstance(b, LazyObs) and list(b) == list(a) == ["image", "wrist_image", "proprio"]
    move = np.array([0.5, -0.3, 0.2, 0, 0, 0, -1.0])
    for _ in range(3):  # unread frames are never rendered
        a, b = eager.step(move)[0], lazy.step(move)[0]
    assert "image" in b and not renders  # membership renders nothing
    np.testing.assert_array_equal(b["proprio"], a["proprio"])
    assert not renders
    np.testing.assert_array_equal(b["image"], a["image"])
    np.testing.assert_array_equal(b["wrist_image"], a["wrist_image"])
    assert len(renders) == 2
    b["image"]  # read twice, rendered once
    assert len(renders) == 2
    stale = lazy.step(move)[0]
    lazy.set_camera(SystemConfig().with_azimuth(30).camera)  # the camera moved: stale too
    with pytest.raises(RuntimeError, match="read after the env moved on"):
        stale["image"]
    assert isinstance(eager.observe(), dict)  # the default renders every step, as before
