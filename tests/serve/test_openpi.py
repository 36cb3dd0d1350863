"""openpi compatibility: openpi-client's WebsocketClientPolicy (when installed) and frames in
its documented msgpack format (always) drive a served policy, probing included."""

from __future__ import annotations

import numpy as np
import pytest
from websockets.sync.client import connect

from icwm.serve.echo_policy import ContextEchoPolicy, expected_actions
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread
from support.openpi_wire import openpi_pack, openpi_unpack
from support.serve_testkit import OBS_SHAPE, PointRobot, make_server

PROXY_VARS = ("http_proxy", "https_proxy", "all_proxy", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY")


def observation(robot: PointRobot, prompt: str | None = "reach the block") -> dict:
    obs = {
        "observation/image": robot.get_observation()["image"],
        "observation/state": robot.pose.astype(np.float32),
        "observation/wrist_image": np.zeros((4, 4, 3), np.uint8),  # ignored
    }
    if prompt is not None:
        obs["prompt"] = prompt
    return obs


def check_episode(srv, replies, sent_images, probes: int):
    phases = [r["icwm"]["phase"] for r in replies]
    assert phases == ["probing"] * probes + ["acting"] * (len(replies) - probes)
    assert all(r["actions"].shape == (3, 7) for r in replies[:probes])  # clip_steps = 3
    (session,) = srv.sessions.values()
    assert session.pool_size == probes
    pool = session.pool()
    for i in range(probes):  # each clip: the obs it was sent from, its chunk, the next obs
        np.testing.assert_array_equal(pool.start_obs[i], sent_images[i])
        np.testing.assert_array_equal(pool.actions[i], replies[i]["actions"])
        np.testing.assert_array_equal(pool.end_obs[i], sent_images[i + 1])
    for r, image in zip(replies[probes:], sent_images[probes:], strict=True):
        np.testing.assert_allclose(r["actions"], expected_actions(pool, image, 5), atol=1e-6)


def run_robot(infer, robot: PointRobot, calls: int):
    replies, images = [], []
    for _ in range(calls):
        obs = observation(robot)
        images.append(obs["observation/image"])
        replies.append(infer(obs))
        for a in replies[-1]["actions"]:
            robot.move_ee_delta(np.asarray(a))
    return replies, images


def test_unmodified_openpi_client_probes_then_acts(monkeypatch):
    pytest.importorskip("openpi_client")
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    for var in PROXY_VARS:  # openpi-client does not pass proxy=None: loopback must be direct
        monkeypatch.delenv(var, raising=False)
    srv = make_server(api_key="s3cret", openpi_probes=4)
    with ServerThread(srv) as url:
        client = WebsocketClientPolicy(host=url, api_key="s3cret")
        assert client.get_server_metadata()["metadata"]["obs_key"] == "image"
        robot = PointRobot()
        replies, images = run_robot(client.infer, robot, 7)
        check_episode(srv, replies, images, probes=4)
        assert all(r["actions"].shape == (5, 7) for r in replies[4:])
        client._ws.close()


def test_openpi_byte_format_probing_errors_and_home_return():
    srv = make_server(openpi_probes=4)
    with ServerThread(srv) as url:
        ws = connect(url, proxy=None, compression=None,
                     additional_headers={"Authorization": "Api-Key unused"})  # fmt: skip
        assert openpi_unpack(ws.recv(timeout=5))["metadata"]["chunk_size"] == 5
        robot = PointRobot()

        def infer(obs):
            ws.send(openpi_pack(obs))
            reply = ws.recv(timeout=10)
            assert isinstance(reply, bytes), reply
            return openpi_unpack(reply)

        replies, images = run_robot(infer, robot, 4)
        # Out-and-back probing: the arm is back where it started.
        np.testing.assert_allclose(robot.pose, robot.home_pose, atol=1e-6)
        (session,) = srv.sessions.values()
        before = session.pool_size
        # A refused call (no prompt, once acting) is a text frame and changes nothing.
        ws.send(openpi_pack(observation(robot, prompt=None)))
        error = ws.recv(timeout=10)
        assert isinstance(error, str) and error.startswith("icwm serve error [bad_request]")
        assert "prompt" in error and session.pool_size == before
        ws.send(openpi_pack({"observation/image": np.zeros((8, 8, 3), np.uint8), "prompt": "x"}))
        assert "has shape (8, 8, 3), expected (16, 16, 3)" in ws.recv(timeout=10)
        more, more_images = run_robot(infer, robot, 2)
        check_episode(srv, replies + more, images + more_images, probes=4)
        assert more[-1]["server_timing"]["infer_ms"] >= 0
        ws.close()
        assert srv.stats["faults"] == 0


def test_protocol_choice_and_non_icwm_policies_act_at_once():
    srv = make_server(protocol="icwm")
    with ServerThread(srv) as url:
        ws = connect(url, proxy=None, compression=None)
        ws.recv(timeout=5)
        ws.send(openpi_pack(observation(PointRobot())))
        from icwm.serve.protocol import unpack

        assert "needs a string 'type'" in unpack(ws.recv(timeout=5))["message"]
        ws.close()
    mv = ContextEchoPolicy(obs_shape=OBS_SHAPE, variant="mv", clip_steps=3)
    srv = PolicyServer(mv, ServerOptions(port=0, ping_interval_s=None, protocol="openpi"))
    with ServerThread(srv) as url:
        ws = connect(url, proxy=None, compression=None)
        ws.recv(timeout=5)
        ws.send(openpi_pack(observation(PointRobot())))
        reply = openpi_unpack(ws.recv(timeout=5))
        assert reply["icwm"]["phase"] == "acting" and reply["actions"].shape == (5, 7)
        ws.close()
