"""End to end on loopback: the simulated tabletop robot probes through the client, the
server holds its pool, then an episode runs on the served action chunks."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from icwm.client import PolicyClient
from icwm.client.sim_robot import SimRobot
from icwm.serve.echo_policy import ContextEchoPolicy, expected_actions
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread
from icwm.types import ClipPool


@pytest.fixture(scope="module")
def sim_robot():
    from icwm.envs import make_env

    env = make_env("tabletop", task="reach_red_block", obs_mode="keypoints")
    yield SimRobot(env, seed=0)
    env.close()


def test_sim_robot_probe_leaves_the_scene_undisturbed_and_returns_home(sim_robot):
    from icwm.client.robot import probe

    sim_robot.reset(seed=1)
    before, home = sim_robot.object_poses(), sim_robot.ee_pose()
    start, actions, end = probe(sim_robot, "keypoints", n_probes=6, clip_steps=4, seed=0)
    assert start.shape == (6, 9, 2) and actions.shape == (6, 4, 7)
    assert np.abs(end[:, 0] - start[:, 0]).max() > 0.02  # the end-effector keypoint moved
    lo, hi = sim_robot.workspace_box()
    assert lo[2] >= 0.12  # probing stays above the task objects
    for name, pose in sim_robot.object_poses().items():
        np.testing.assert_allclose(pose, before[name], atol=1e-4, err_msg=name)
    np.testing.assert_allclose(sim_robot.ee_pose(), home, atol=1e-6)
    assert sim_robot.env.steps == 0  # probing does not eat into the episode's step budget


def test_sim_robot_move_home_drives_back():
    from icwm.envs import make_env

    env = make_env("tabletop", task="reach_red_block", obs_mode="keypoints")
    robot = SimRobot(env, seed=2, home="move")
    home = robot.ee_pose()
    for _ in range(4):
        robot.move_ee_delta(np.array([1.0, 0.5, 0.5, 0, 0, 0, -1], np.float32))
    assert np.linalg.norm(robot.ee_pose()[:3] - home[:3]) > 0.1
    robot.home()
    assert np.linalg.norm(robot.ee_pose()[:3] - home[:3]) < 0.02
    env.close()


def test_probe_then_episode_through_the_client(sim_robot):
    policy = ContextEchoPolicy(obs_mode="keypoints", obs_shape=(9, 2), clip_steps=4)
    server = PolicyServer(policy, ServerOptions(port=0, ping_interval_s=None))
    with ServerThread(server) as url:
        client = PolicyClient(url)
        sim_robot.reset(seed=3)
        reply = client.probe(sim_robot, n_probes=20, seed=0)
        assert reply["pool_size"] == 20
        (session,) = server.sessions.values()
        pool = session.pool()
        assert pool.start_obs.shape == (20, 9, 2) and pool.actions.shape == (20, 4, 7)
        steps = 0
        while steps < 30:
            obs = sim_robot.get_observation()
            chunk = client.infer(obs, sim_robot.instruction)
            want = expected_actions(
                ClipPool(pool.start_obs, pool.actions, pool.end_obs, {}), obs["keypoints"], 5
            )
            np.testing.assert_allclose(chunk, want, atol=1e-6)
            for action in chunk:
                sim_robot.move_ee_delta(action)
                steps += 1
        assert sim_robot.env.steps == 30
        assert session.policy.set_context_calls == 1 and session.policy.predict_calls == 6
        client.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_icwm_serve_command_answers_health_and_clients():
    port = _free_port()
    env = {**os.environ, "ICWM_API_KEY": "k"}
    cmd = [
        sys.executable,
        "-m",
        "icwm",
        "serve",
        "--policy",
        "echo",
        "--port",
        str(port),
        "--echo-obs-shape",
        "16",
        "16",
        "3",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        deadline = time.time() + 60
        while True:
            try:
                with opener.open(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                    assert r.read() == b"ok\n"
                break
            except OSError:
                assert proc.poll() is None, proc.stdout.read().decode()
                assert time.time() < deadline, "icwm serve did not come up"
                time.sleep(0.2)
        client = PolicyClient(f"ws://127.0.0.1:{port}", api_key="k")
        assert client.metadata["obs_shape"] == [16, 16, 3]
        with pytest.raises(ConnectionRefusedError, match="401"):
            PolicyClient(f"ws://127.0.0.1:{port}")
        client.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
