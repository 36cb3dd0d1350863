"""Server behaviour over a real loopback websocket (127.0.0.1 only)."""

from __future__ import annotations

import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from icwm.client import PolicyClient
from icwm.serve.echo_policy import ContextEchoPolicy, expected_actions
from icwm.serve.protocol import ServerError, pack, unpack
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread
from icwm.types import ClipPool
from support.serve_testkit import OBS_SHAPE, PointRobot, make_server

IMAGE = np.full(OBS_SHAPE, 51, np.uint8)  # observation level 0.2 -> gripper -0.6


def raw_session(url, **kw):
    """A bare websocket that has read the metadata frame."""
    ws = connect(url, proxy=None, compression=None, **kw)
    hello = unpack(ws.recv(timeout=5))
    assert hello["type"] == "metadata"
    return ws, hello


def ask(ws, message):
    ws.send(message if isinstance(message, (bytes, str)) else pack(message))
    return unpack(ws.recv(timeout=5))


def pool_arrays(m=4, k=3, value=0.25, seed=0):
    rng = np.random.default_rng(seed)
    start = rng.integers(0, 255, (m, *OBS_SHAPE), dtype=np.uint8)
    end = rng.integers(0, 255, (m, *OBS_SHAPE), dtype=np.uint8)
    return start, np.full((m, k, 7), value, np.float32), end


def test_metadata_on_connect_describes_the_policy(server):
    _, url = server
    ws, hello = raw_session(url)
    meta = hello["metadata"]
    assert meta["obs_key"] == "image" and meta["obs_shape"] == list(OBS_SHAPE)
    assert meta["image_size"] == [16, 16] and meta["chunk_size"] == 5
    assert meta["variant"] == "icwm" and meta["context_size"] == 5 and meta["clip_steps"] == 3
    assert meta["action_space"] == {"shape": [7], "low": -1.0, "high": 1.0}
    assert hello["protocol_version"] == 1 and len(hello["session_id"]) == 12
    assert ask(ws, {"type": "metadata"})["metadata"] == meta
    ws.close()


def test_probe_then_infer_returns_the_policy_chunk_and_timing(server):
    srv, url = server
    client = PolicyClient(url)
    start, actions, end = pool_arrays(value=0.25)
    reply = client.send_pool(start, actions, end)
    assert reply["pool_size"] == 4 and reply["timing"]["context_ms"] >= 0
    chunk = client.infer({"image": IMAGE}, "pick up the block")
    want = expected_actions(ClipPool(start, actions, end, {}), IMAGE, 5)
    np.testing.assert_allclose(chunk, want, atol=1e-6)
    assert chunk.shape == (5, 7) and chunk.dtype == np.float32
    assert {"infer_ms", "queue_ms", "server_ms"} <= set(client.last_timing)
    assert client.last_timing["server_ms"] >= client.last_timing["infer_ms"]
    # The context is installed once per session, not once per step.
    for _ in range(5):
        client.infer({"image": IMAGE}, "pick up the block")
    (session,) = srv.sessions.values()
    assert session.policy.set_context_calls == 1 and session.policy.predict_calls == 6
    client.reset()
    np.testing.assert_allclose(client.infer({"image": IMAGE}, "again"), want, atol=1e-6)
    assert session.policy.set_context_calls == 1
    client.close()


def test_icwm_policy_refuses_to_act_without_a_pool(server):
    _, url = server
    client = PolicyClient(url)
    with pytest.raises(ServerError, match="needs the robot's probe pool first"):
        client.infer({"image": IMAGE}, "x")
    client.close()


def test_streamed_probe_frames_build_the_same_pool(server, point_robot):
    srv, url = server
    client = PolicyClient(url)
    reply = client.probe(point_robot, n_probes=5, seed=3, stream=True)
    assert reply["pool_size"] == 5 and reply["pending_actions"] == 0
    streamed = client.infer({"image": IMAGE}, "x")
    whole = PolicyClient(url)
    whole.probe(PointRobot(), n_probes=5, seed=3)  # same seed: the same motions, sent at once
    np.testing.assert_allclose(whole.infer({"image": IMAGE}, "x"), streamed, atol=1e-6)
    pools = [s.pool() for s in srv.sessions.values()]
    np.testing.assert_array_equal(pools[0].actions, pools[1].actions)
    np.testing.assert_array_equal(pools[0].start_obs, pools[1].start_obs)
    assert pools[0].actions.shape == (5, 3, 7)  # clip_steps from the server's metadata
    client.close()
    whole.close()


def test_probe_frame_errors_name_the_problem(server):
    _, url = server
    ws, _ = raw_session(url)
    action = np.zeros(7, np.float32)
    frame = {"type": "probe_frame", "obs": IMAGE, "action": action}
    assert "no clip was started" in ask(ws, frame)["message"]
    assert ask(ws, {"type": "probe_frame", "obs": IMAGE})["pending_actions"] == 0
    r = ask(ws, {**frame, "clip_end": True})  # 1 action; the policy's clips have 3
    assert r["type"] == "error" and "every clip needs the same count" in r["message"]
    assert ask(ws, frame)["pending_actions"] == 1  # the refused frame changed nothing
    assert ask(ws, frame)["pending_actions"] == 2
    assert ask(ws, {**frame, "clip_end": True})["pool_size"] == 1
    ws.close()


def test_sessions_keep_their_own_pools_concurrently(server):
    srv, url = server
    results, errors = {}, []

    def robot(value):
        try:
            client = PolicyClient(url)
            client.send_pool(*pool_arrays(value=value, seed=int(value * 10) + 5))
            for _ in range(20):
                results.setdefault(value, []).append(client.infer({"image": IMAGE}, "x"))
            client.close()
        except Exception as e:  # surfaced below; a thread's exception would be lost
            errors.append(e)

    values = [-0.5, 0.1, 0.7]
    threads = [threading.Thread(target=robot, args=(v,)) for v in values]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors
    for v in values:
        chunks = np.stack(results[v])
        np.testing.assert_allclose(chunks[:, :, :6], v, atol=1e-6)  # its own pool's mean


@pytest.mark.parametrize(
    ("message", "match"),
    [
        (
            {"type": "infer", "obs": {"image": np.zeros((8, 8, 3), np.uint8)}, "instruction": "x"},
            r"obs\['image'\] has shape \(8, 8, 3\), expected \(16, 16, 3\)",
        ),
        (
            {"type": "infer", "obs": {"image": IMAGE.astype(np.float32)}, "instruction": "x"},
            "has dtype float32, expected uint8",
        ),
        ({"type": "infer", "obs": {"image": IMAGE}}, r"missing field\(s\) \['instruction'\]"),
        (
            {"type": "infer", "obs": {"rgb": IMAGE}, "instruction": "x"},
            r"missing key\(s\) \['image'\]",
        ),
        (
            {"type": "infer", "obs": {"image": IMAGE, "depth": IMAGE}, "instruction": "x"},
            r"unknown key\(s\) \['depth'\]",
        ),
        (
            {"type": "infer", "obs": {"image": IMAGE.tolist()}, "instruction": "x"},
            "must be a numpy array",
        ),
        ({"type": "infer", "obs": {"image": IMAGE}, "instruction": ""}, "non-empty string"),
        ({"type": "fly"}, r"unknown message type 'fly'; valid: \['infer'"),
        ({"type": "reset", "hard": True}, r"unknown field\(s\) \['hard'\]"),
        (
            {
                "type": "probe_clips",
                "start_obs": IMAGE[None],
                "actions": np.zeros((1, 3, 6), np.float32),
                "end_obs": IMAGE[None],
            },
            r"actions has shape \(1, 3, 6\), expected",
        ),
        (
            {
                "type": "probe_clips",
                "start_obs": IMAGE[None],
                "actions": np.full((1, 3, 7), 2.0, np.float32),
                "end_obs": IMAGE[None],
            },
            r"must lie in \[-1, 1\]",
        ),
        (
            {
                "type": "probe_clips",
                "start_obs": IMAGE[None],
                "actions": np.full((1, 3, 7), np.nan, np.float32),
                "end_obs": IMAGE[None],
            },
            "NaN",
        ),
        (
            {
                "type": "probe_clips",
                "start_obs": IMAGE[None],
                "actions": np.zeros((1, 3, 7), np.float32),
                "end_obs": np.stack([IMAGE] * 2),
            },
            r"end_obs has shape \(2, 16, 16, 3\)",
        ),
    ],
)
def test_bad_requests_get_an_error_naming_the_problem(server, message, match):
    _, url = server
    ws, _ = raw_session(url)
    reply = ask(ws, message)
    assert reply["type"] == "error"
    assert __import__("re").search(match, reply["message"]), reply["message"]
    assert "traceback" not in reply  # the client's fault: no server traceback
    assert ask(ws, {"type": "metadata"})["type"] == "metadata"  # the session goes on
    ws.close()


def test_non_msgpack_and_text_frames_get_errors(server):
    _, url = server
    ws, _ = raw_session(url)
    assert "not a msgpack message" in ask(ws, b"\xc1 garbage")["message"]
    assert "text frames" in ask(ws, "hello")["message"]
    assert "must be a msgpack map" in ask(ws, msgpack.packb([1, 2, 3]))["message"]
    ws.close()


def test_oversized_message_closes_with_1009_and_the_server_goes_on(server):
    srv, url = server
    ws, _ = raw_session(url)
    ws.send(b"\x00" * (srv.options.max_message_bytes + 1))
    with pytest.raises(ConnectionClosed) as info:
        ws.recv(timeout=5)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1009
    ws2, _ = raw_session(url)
    assert ask(ws2, {"type": "metadata"})["type"] == "metadata"
    ws2.close()


def test_disconnect_mid_request_drops_the_session_only(server):
    srv, url = server
    client = PolicyClient(url)
    client.send_pool(*pool_arrays())
    ws, _ = raw_session(url)
    start, actions, end = pool_arrays()
    ws.send(pack({"type": "probe_clips", "start_obs": start, "actions": actions, "end_obs": end}))
    ws.close()  # gone before the reply
    deadline = time.time() + 5
    while len(srv.sessions) > 1 and time.time() < deadline:
        time.sleep(0.01)
    assert len(srv.sessions) == 1
    assert client.infer({"image": IMAGE}, "x").shape == (5, 7)
    client.close()


class FaultyPolicy(ContextEchoPolicy):
    def predict_action(self, obs, instruction):
        raise RuntimeError("model exploded")


def test_server_fault_is_logged_not_sent_and_the_server_keeps_serving(caplog):
    srv = PolicyServer(
        FaultyPolicy(obs_shape=OBS_SHAPE, variant="mv"), ServerOptions(port=0, ping_interval_s=None)
    )
    with ServerThread(srv) as url, caplog.at_level("ERROR", logger="icwm.serve"):
        client = PolicyClient(url)
        with pytest.raises(ServerError, match=r"server fault (\w+); see the server log") as info:
            client.infer({"image": IMAGE}, "x")
        assert info.value.code == "server_fault"
        text = info.value.server_message
        assert "model exploded" not in text and "Traceback" not in text and "/" not in text
        fault_id = text.split()[2].rstrip(";")
        logged = "\n".join(r.getMessage() + (r.exc_text or "") for r in caplog.records)
        assert fault_id in logged and "model exploded" in caplog.text
        assert client.request({"type": "metadata"})["type"] == "metadata"
        assert srv.stats["faults"] == 1
        client.close()


def test_api_key_is_required_when_set_and_healthz_stays_open():
    srv = make_server(api_key="s3cret")
    with ServerThread(srv) as url:
        with pytest.raises(ConnectionRefusedError, match="401.*API key"):
            PolicyClient(url)
        with pytest.raises(ConnectionRefusedError, match="401"):
            PolicyClient(url, api_key="wrong")
        client = PolicyClient(url, api_key="s3cret")
        assert client.metadata["obs_key"] == "image"
        bearer = connect(url, proxy=None, additional_headers={"Authorization": "Bearer s3cret"})
        assert unpack(bearer.recv(timeout=5))["type"] == "metadata"
        bearer.close()
        http_url = url.replace("ws://", "http://")
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(http_url + "/healthz", timeout=5) as r:
            assert r.status == 200 and r.read() == b"ok\n"
        with pytest.raises(urllib.error.HTTPError):
            opener.open(http_url + "/other", timeout=5)
        client.close()


def test_client_reconnects_with_backoff_and_replays_the_pool():
    srv = make_server()
    with ServerThread(srv) as url:
        port = srv.port
        client = PolicyClient(url, backoff_s=0.05, max_backoff_s=0.2)
        client.send_pool(*pool_arrays(value=0.3))
        before = client.infer({"image": IMAGE}, "x")
    # The server is gone; a new one comes up on the same port a little later.
    srv2 = PolicyServer(
        ContextEchoPolicy(obs_shape=OBS_SHAPE, clip_steps=3),
        ServerOptions(port=port, ping_interval_s=None),
    )
    thread2 = ServerThread(srv2)
    starter = threading.Timer(0.3, thread2.__enter__)
    starter.start()
    try:
        after = client.infer({"image": IMAGE}, "x")  # retries until srv2 is up
        np.testing.assert_allclose(after, before, atol=1e-6)  # the pool came back with it
        assert client.reconnects == 1 and len(srv2.sessions) == 1
    finally:
        starter.join()
        client.close()
        thread2.__exit__(None, None, None)


def test_unreachable_server_gives_up_after_the_retries():
    with pytest.raises(ConnectionError, match="after 3 attempts"):
        PolicyClient("ws://127.0.0.1:9", max_retries=2, backoff_s=0.01)


class OraclePolicy(ContextEchoPolicy):
    """An EXP-like policy: reads the camera angle via set_system and wants proprio."""

    def __init__(self):
        super().__init__(obs_shape=OBS_SHAPE, variant="exp", clip_steps=3)
        self.camera = None

    def set_system(self, psi):
        self.camera = psi.camera.azimuth_deg

    def predict_action(self, obs, instruction):
        out = super().predict_action(obs, instruction)
        out[:, 0] = self.camera / 360.0 if self.camera is not None else -1.0
        out[:, 1] = obs["proprio"][0]
        return out

    def metadata(self):
        meta = {**super().metadata(), "use_proprio": True, "backbone": "oracle"}
        del meta["model"]  # as ModelPolicy: the backbone names the model
        return meta


def test_psi_reaches_set_system_and_proprio_is_required_when_used():
    from icwm.envs.psi import SystemConfig

    srv = PolicyServer(OraclePolicy(), ServerOptions(port=0, ping_interval_s=None))
    with ServerThread(srv) as url:
        client = PolicyClient(url)
        assert client.metadata["model"] == "oracle" and client.metadata["use_proprio"]
        with pytest.raises(ServerError, match=r"missing key\(s\) \['proprio'\]"):
            client.infer({"image": IMAGE}, "x")
        proprio = np.full(8, 0.5, np.float32)
        assert client.infer({"image": IMAGE, "proprio": proprio}, "x")[0, 0] == -1.0
        with pytest.raises(ServerError, match="psi is not a SystemConfig"):
            client.send_pool(*pool_arrays(), psi={"camera": {"elevation_deg": 120}})
        psi = SystemConfig().with_azimuth(90.0).to_dict()
        client.send_pool(*pool_arrays(), psi=psi)
        chunk = client.infer({"image": IMAGE, "proprio": proprio}, "x")
        np.testing.assert_allclose(chunk[:, :2], [[0.25, 0.5]] * 5)
        with pytest.raises(ServerError, match=r"obs\['proprio'\] has dtype float64"):
            client.infer({"image": IMAGE, "proprio": proprio.astype(np.float64)}, "x")
        client.close()
