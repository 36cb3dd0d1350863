"""icwm.geometry: the numpy rotations the client shares with the simulators."""

import subprocess
import sys

import numpy as np
import pytest

from icwm.geometry import (
    quat_from_rot,
    rot_from_quat,
    rot_from_rotvec,
    rot_from_rpy,
    rotvec_from_rot,
    rpy_from_rot,
)


def _random_rotations(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n, 3))
    w *= rng.uniform(0.0, np.pi, (n, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    return [rot_from_rotvec(v) for v in w]


def test_conversions_round_trip():
    rng = np.random.default_rng(0)
    for rpy in rng.uniform(-1.4, 1.4, (50, 3)):
        r = rot_from_rpy(rpy)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(rpy_from_rot(r), rpy, atol=1e-9)
        np.testing.assert_allclose(rot_from_rotvec(rotvec_from_rot(r)), r, atol=1e-9)
        np.testing.assert_allclose(rot_from_quat(quat_from_rot(r)), r, atol=1e-12)
    # A half turn about z: the axis comes from the symmetric part.
    np.testing.assert_allclose(
        np.abs(rotvec_from_rot(np.diag([-1.0, -1.0, 1.0]))), [0, 0, np.pi], atol=1e-9
    )


def test_rpy_from_rot_takes_a_batch():
    rots = np.stack(_random_rotations(20))
    batched = rpy_from_rot(rots)
    assert batched.shape == (20, 3)
    np.testing.assert_array_equal(batched, [rpy_from_rot(r) for r in rots])


@pytest.mark.parametrize("angle", np.linspace(0.0, 2 * np.pi, 13))
def test_quat_from_rot_is_exact_at_half_turns(angle):
    """A half turn about a horizontal axis (the gripper pointing down, LIBERO's home):
    w = 0 and r - r^T = 0, where a sign taken from r - r^T would be noise."""
    q = np.array([0.0, np.cos(angle), np.sin(angle), 0.0])
    r = rot_from_quat(q)
    back = quat_from_rot(r)
    assert back[0] >= 0
    np.testing.assert_allclose(rot_from_quat(back), r, atol=1e-12)


def test_numpy_set_agrees_with_mujoco_to_rounding():
    """The simulator's controller uses MuJoCo's C conversions; the client uses these."""
    from icwm.envs import controller

    for r in _random_rotations(200, seed=1):
        np.testing.assert_allclose(rotvec_from_rot(r), controller.rotvec_from_rot(r), atol=1e-9)
        q, q_mj = quat_from_rot(r), controller.quat_from_rot(r)
        np.testing.assert_allclose(q, q_mj * np.sign(q_mj[0]), atol=1e-12)  # q and -q: one turn
        np.testing.assert_allclose(rot_from_quat(q), controller.rot_from_quat(q), atol=1e-12)


def test_the_client_imports_neither_torch_nor_mujoco():
    code = (
        "import sys\n"
        "import icwm.client, icwm.client.robot, icwm.client.ur5e, icwm.client.client\n"
        "heavy = sorted(m for m in ('torch', 'mujoco', 'scipy', 'matplotlib', 'zarr', 'tyro')\n"
        "               if m in sys.modules)\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
