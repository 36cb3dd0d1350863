import mujoco
import numpy as np
import pytest

from icwm.envs import make_env
from icwm.envs.camera import free_camera
from icwm.envs.psi import CameraConfig
from icwm.envs.raymap import project_pixels, ray_map, ray_point_distance

CAMERAS = [
    CameraConfig(),
    CameraConfig(azimuth_deg=225.0, elevation_deg=20.0, distance=0.9, fovy_deg=60.0),
    CameraConfig(azimuth_deg=313.0, elevation_deg=55.0, distance=1.7, fovy_deg=30.0,
                 lookat=(0.1, -0.05, 0.02)),
]  # fmt: skip


def _rays_at(rays: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """The ray [6] of the pixel containing continuous coordinates (column, row)."""
    u, v = (int(np.floor(x)) for x in pixel)
    return rays[:, v, u]


@pytest.mark.parametrize("cam", CAMERAS)
def test_unit_directions_and_orthogonal_moments(cam):
    rays = ray_map(cam, 24, 32)
    assert rays.shape == (6, 24, 32) and rays.dtype == np.float32
    d, m = rays[:3], rays[3:]
    np.testing.assert_allclose(np.linalg.norm(d, axis=0), 1.0, atol=1e-6)
    np.testing.assert_allclose((d * m).sum(0), 0.0, atol=1e-6)
    # every ray starts at the camera centre: c x d = m
    c = np.asarray(cam.position())
    flat = rays.reshape(6, -1).T
    np.testing.assert_allclose(ray_point_distance(flat, c), 0.0, atol=1e-5)
    assert not rays.flags.writeable


@pytest.mark.parametrize("cam", CAMERAS)
def test_centre_ray_passes_through_lookat(cam):
    # Even size: the image centre is the corner of 4 pixels, each ray within half a pixel.
    size = 64
    rays = ray_map(cam, size, size)
    half_pixel = cam.distance * np.tan(np.radians(cam.fovy_deg) / 2) / size  # metres
    for v in (31, 32):
        for u in (31, 32):
            dist = ray_point_distance(rays[:, v, u], np.asarray(cam.lookat))
            assert dist < 1.5 * half_pixel
    # Odd size: the centre pixel's ray is exactly the optical axis.
    odd = ray_map(cam, 33, 33)[:, 16, 16]
    assert ray_point_distance(odd, np.asarray(cam.lookat)) < 1e-6
    forward = np.asarray(cam.lookat) - np.asarray(cam.position())
    np.testing.assert_allclose(odd[:3], forward / np.linalg.norm(forward), atol=1e-6)


@pytest.mark.parametrize("cam", CAMERAS)
def test_a_world_points_pixel_ray_passes_through_it(cam):
    rng = np.random.default_rng(0)
    points = np.asarray(cam.lookat) + rng.uniform(-0.2, 0.2, size=(50, 3))
    h, w = 48, 64
    rays = ray_map(cam, h, w)
    pix = project_pixels(cam, points, h, w)
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
    assert inside.sum() > 30
    depth = np.linalg.norm(points - np.asarray(cam.position()), axis=1)
    pixel_m = depth * 2 * np.tan(np.radians(cam.fovy_deg) / 2) / h  # one pixel at p
    for p, uv, one in zip(points[inside], pix[inside], pixel_m[inside], strict=True):
        assert ray_point_distance(_rays_at(rays, uv), p) < one  # within one pixel


def _mujoco_pixel(model, data, cam: CameraConfig, point: np.ndarray, h: int, w: int):
    """(column, row) of a world point through MuJoCo's own render camera: the OpenGL
    camera ``mjv_updateScene`` builds for the env's free camera (mono rendering uses the
    average of its two stereo eyes, which sit ``ipd / 2`` either side)."""
    model.vis.global_.fovy = cam.fovy_deg
    scene = mujoco.MjvScene(model, maxgeom=100)
    mujoco.mjv_updateScene(
        model, data, mujoco.MjvOption(), None, free_camera(cam), mujoco.mjtCatBit.mjCAT_ALL, scene
    )
    gl = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])
    fwd, up = np.asarray(gl.forward, float), np.asarray(gl.up, float)
    right = np.cross(fwd, up)
    rel = point - np.asarray(gl.pos, float)
    z = rel @ fwd
    half_h = (gl.frustum_top - gl.frustum_bottom) / 2
    y_ndc = ((rel @ up) / z * gl.frustum_near - (gl.frustum_top + gl.frustum_bottom) / 2) / half_h
    x_ndc = ((rel @ right) / z * gl.frustum_near - gl.frustum_center) / (half_h * w / h)
    return np.array([(x_ndc + 1) / 2 * w, (1 - y_ndc) / 2 * h])


@pytest.fixture(scope="module")
def env():
    e = make_env(task="reach_red_block", image_size=64)
    e.reset(seed=3)
    yield e
    e.close()


@pytest.mark.parametrize("cam", CAMERAS)
def test_matches_mujocos_render_camera(env, cam):
    tcp = np.asarray(env.data.site_xpos[env._tcp], dtype=float)  # world frame
    for point in (tcp, np.asarray(cam.lookat, float)):
        for h, w in ((64, 64), (48, 80)):
            ours = project_pixels(cam, point, h, w)
            theirs = _mujoco_pixel(env.model, env.data, cam, point, h, w)
            np.testing.assert_allclose(ours, theirs, atol=1e-3)  # MuJoCo's camera is float32
            rays = ray_map(cam, h, w)
            depth = np.linalg.norm(point - np.asarray(cam.position()))
            one_pixel = depth * 2 * np.tan(np.radians(cam.fovy_deg) / 2) / h
            assert ray_point_distance(_rays_at(rays, theirs), point) < one_pixel


def test_rendered_block_lies_on_its_pixels_ray(env):
    """The red block's rendered centroid: the ray through it passes through the block."""
    env.reset(seed=1)
    a = env._free_adr["red_block"]
    top = np.array([0.06, -0.08, 0.045])  # the block's top-face centre (half size 0.0225)
    env.data.qpos[a : a + 3] = [top[0], top[1], 0.0225]
    mujoco.mj_forward(env.model, env.data)
    for cam in (CameraConfig(azimuth_deg=60.0), CameraConfig(azimuth_deg=255.0, distance=1.0)):
        env.set_camera(cam)
        img = env.render_views([env.psi])[0]
        r, g, b = (img[..., i].astype(int) for i in range(3))
        rows, cols = np.nonzero((r > 150) & (g < 80) & (b < 80))
        assert len(rows) > 3
        ray = _rays_at(ray_map(cam, *img.shape[:2]), np.array([cols.mean(), rows.mean()]))
        centre = top - [0, 0, 0.0225]
        assert ray_point_distance(ray, centre) < 0.03  # inside the 4.5 cm block
