"""Hostile-client bounds of the server, one test per finding of issue 20 (loopback only)."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
import tracemalloc
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from icwm.client import PolicyClient
from icwm.serve.echo_policy import ContextEchoPolicy
from icwm.serve.protocol import (
    MAX_ERROR_CHARS,
    NDARRAY_EXT,
    DecodeLimits,
    LimitError,
    ProtocolError,
    decode,
    pack,
    unpack,
)
from icwm.serve.schema import ServerMetadata, check_psi
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread
from icwm.serve.session import Session, SessionLimits
from support.serve_testkit import OBS_SHAPE, make_server

IMAGE = np.full(OBS_SHAPE, 51, np.uint8)


def raw_session(url, **kw):
    ws = connect(url, proxy=None, compression=None, **kw)
    assert unpack(ws.recv(timeout=5))["type"] == "metadata"
    return ws


def ask(ws, message, timeout=10):
    ws.send(message if isinstance(message, (bytes, str)) else pack(message))
    return unpack(ws.recv(timeout=timeout))


def pool(m=4, k=3, value=0.25):
    start = np.zeros((m, *OBS_SHAPE), np.uint8)
    return {"start_obs": start, "actions": np.full((m, k, 7), value, np.float32), "end_obs": start}


def empty_arrays_frame(n: int) -> bytes:
    """``n`` empty float32 arrays in one list (cheap to send, costly to decode: issue item 1)."""
    ext = msgpack.ExtType(NDARRAY_EXT, msgpack.packb(["float32", [0], b""]))
    return msgpack.packb({"type": "infer", "obs": {"image": [ext] * n}, "instruction": "x"})


def healthz_ms(port: int) -> float:
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    t0 = time.perf_counter()
    opener.open(f"http://127.0.0.1:{port}/healthz", timeout=10).close()
    return (time.perf_counter() - t0) * 1e3


# 1. decode cost bound, off the event loop ------------------------------------------------
@pytest.mark.parametrize(
    ("value", "limit"),
    [
        ([np.zeros(0, np.float32)] * 9, "max_arrays"),
        ([np.zeros(6, np.uint8)] * 2, "max_elements"),
        ({f"k{i}": 1 for i in range(9)}, "max_keys"),
        ([{"a": 1}] * 9, "max_keys"),  # all maps together
        ([0] * 21, "max_items"),
        ([[0] * 8] * 3, "max_items"),  # all lists together
        ("x" * 101, "max_str_chars"),
        ([[[[[[1]]]]]], "max_depth"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [0]}, None),
    ],
)
def test_every_decode_bound_is_enforced(value, limit):
    limits = DecodeLimits(
        max_arrays=8, max_elements=10, max_keys=8, max_items=20, max_depth=4, max_str_chars=100
    )
    frame = pack({"type": "x", "v": value})
    if limit is None:  # an openpi __ndarray__ map decodes to an array
        assert decode(frame, limits)["v"].shape == (0,)
        return
    with pytest.raises(LimitError, match=limit):
        decode(frame, limits)
    decode(frame, DecodeLimits())  # within the defaults it is a fine message


def test_a_costly_frame_is_refused_fast_and_never_blocks_healthz():
    srv = make_server(max_message_bytes=32 * 2**20)
    with ServerThread(srv) as url:
        ws = raw_session(url)
        frame = empty_arrays_frame(1_900_000)  # ~30 MB: took ~16 s on the event loop before
        t0 = time.perf_counter()
        ws.send(frame)
        reply = unpack(ws.recv(timeout=30))
        assert reply["code"] == "too_large" and "limit max_" in reply["message"]
        assert time.perf_counter() - t0 < 10.0
        ws.close()
    # With no array bound the decode runs long, but in a worker thread: /healthz is
    # answered while it runs (on the event loop it would come after the reply).
    unbounded = DecodeLimits(max_arrays=10**8, max_items=10**8, max_depth=10**8)
    srv = make_server(max_message_bytes=32 * 2**20, limits=unbounded)
    with ServerThread(srv) as url:
        ws = raw_session(url)
        replied: list[float] = []
        # ~3 s of decoding at ~8 us per array (40,000 took 0.3 s: on a fast machine it
        # finished before the 0.2 s wait below and the check raced)
        ws.send(empty_arrays_frame(400_000))

        def wait_reply() -> None:
            assert unpack(ws.recv(timeout=300))["type"] == "error"  # a list is not an image
            replied.append(time.perf_counter())

        waiter = threading.Thread(target=wait_reply)
        waiter.start()
        time.sleep(0.2)  # the server is now decoding
        healthz_ms(srv.port)
        answered = time.perf_counter()
        waiter.join(timeout=300)
        assert replied and answered < replied[0]
        ws.close()


# 2. memory: receive queue, connection cap, session bytes, idle timeout ------------------
def test_receive_queue_and_connection_cap_are_configurable():
    srv = make_server(max_queue=1, max_connections=2)
    with ServerThread(srv) as url:
        a, b = raw_session(url), raw_session(url)
        (conn, *_) = srv._server.connections
        assert conn.recv_messages.high == 1  # frames buffered before reading pauses
        with pytest.raises(InvalidStatus) as info:
            raw_session(url)
        assert info.value.response.status_code == 503
        assert b"max_connections" in info.value.response.body
        a.close()
        deadline = time.time() + 5
        while len(srv.sessions) > 1 and time.time() < deadline:
            time.sleep(0.01)
        c = raw_session(url)  # room again
        assert ask(c, {"type": "metadata"})["type"] == "metadata"
        b.close(), c.close()
        assert srv.stats["refused"] == 1


def buffered_frames(max_queue: int) -> float:
    """Memory the server gains (in frames) while one client floods it with 40 frames of
    786 KB without reading replies and the model takes 400 ms per call (issue item 2)."""
    shape = (512, 512, 3)
    policy = ContextEchoPolicy(obs_shape=shape, variant="mv", delay_ms=400)
    opts = ServerOptions(port=0, ping_interval_s=None, max_queue=max_queue, close_timeout_s=0.5)
    srv = PolicyServer(policy, opts)
    frame = pack({"type": "infer", "obs": {"image": np.zeros(shape, np.uint8)}, "instruction": "x"})
    with ServerThread(srv) as url:
        ws = raw_session(url, max_size=None)
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]

            def send_all() -> None:  # blocks once the server stops reading: that is the point
                with contextlib.suppress(ConnectionClosed, OSError):
                    for _ in range(40):
                        ws.send(frame)

            flood = threading.Thread(target=send_all, daemon=True)
            flood.start()
            (conn,) = srv._server.connections
            deadline = time.time() + 60
            while not conn.recv_messages.paused and time.time() < deadline:
                time.sleep(0.01)  # until the server stops reading: its queue is full
            assert conn.recv_messages.paused
            grown = tracemalloc.get_traced_memory()[0] - base
        finally:
            tracemalloc.stop()
        ws.socket.shutdown(socket.SHUT_RDWR)  # abrupt: a close handshake would wait its turn
        flood.join(timeout=10)
    return grown / len(frame)


def test_a_flooding_connection_buffers_only_max_queue_frames():
    bounded, loose = buffered_frames(2), buffered_frames(16)
    # ~5 vs ~16 frames on an idle machine; frames in flight (decoder thread, socket
    # buffers) add a few under load, so the bound is on the gap the queue size makes
    assert bounded < 10 and loose > bounded + 6, (bounded, loose)


def test_session_memory_cap_refuses_and_keeps_the_old_pool(server):
    srv = make_server(max_session_bytes=40_000)  # 16x16x3 obs: 768 B each
    with ServerThread(srv) as url:
        ws = raw_session(url)
        assert ask(ws, {"type": "probe_clips", **pool(m=20)})["pool_size"] == 20
        reply = ask(ws, {"type": "probe_clips", **pool(m=30, value=0.5)})
        assert reply["code"] == "too_large" and "max_session_bytes" in reply["message"]
        (session,) = srv.sessions.values()
        assert session.pool_size == 20 and session.pool().actions[0, 0, 0] == 0.25
        ws.close()


def test_idle_connections_are_closed():
    srv = make_server(idle_timeout_s=0.3)
    with ServerThread(srv) as url:
        ws = raw_session(url)
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=5)
        assert info.value.rcvd.code == 1001 and "idle" in info.value.rcvd.reason
        deadline = time.time() + 5
        while srv.sessions and time.time() < deadline:
            time.sleep(0.01)
        assert not srv.sessions


# 3 + 6. psi: any nesting, finite numbers, shapes ------------------------------------------
def deep(n: int):
    value: dict = {}
    for _ in range(n):
        value = {"camera": value}
    return value


@pytest.mark.parametrize(
    ("psi", "match"),
    [
        (deep(1000), "psi"),
        ({"camera": {"azimuth_deg": float("nan")}}, "camera.azimuth_deg must be finite"),
        ({"camera": {"azimuth_deg": float("inf")}}, "must be finite"),
        ({"camera": {"lookat": "up"}}, "lookat must be 3 numbers"),
        ({"camera": {"lookat": [0, 0, "x"]}}, "camera.lookat must be a number"),
        ({"camera": {"lookat": [0, 0]}}, "lookat must be 3 numbers"),
        ({"camera": {"distance": True}}, "must be a number"),
        ({"camera": {"fov": 1}}, r"unknown key\(s\) \['fov'\]"),
        ({"morphology": {"link_scale": 9}}, "link_scale must be in"),
        ({"extra": 1}, "unknown key"),
        ([1], "psi must be a map"),
    ],
)
def test_psi_is_validated_without_recursion(psi, match):
    with pytest.raises(ProtocolError, match=match):
        check_psi(psi)


def test_deep_psi_over_the_wire_is_a_client_error_without_internals(server):
    srv, url = server
    ws = raw_session(url)
    frame = msgpack.packb({"type": "probe_clips", **{k: 0 for k in pool()}, "psi": deep(1000)})
    reply = ask(ws, frame)
    assert reply["type"] == "error" and reply["code"] in ("too_large", "bad_request")
    assert "Traceback" not in str(reply) and ".py" not in reply["message"]
    psi = {"camera": {"azimuth_deg": float("nan")}}
    reply = ask(ws, {"type": "probe_clips", **pool(), "psi": psi})
    assert reply["code"] == "bad_request" and "finite" in reply["message"]
    assert srv.stats["faults"] == 0
    ws.close()


# 4. a refused request changes nothing ------------------------------------------------------
def test_oversize_replacing_pool_leaves_the_old_pool_and_context(server):
    srv, url = server
    client = PolicyClient(url)
    client.send_pool(pool()["start_obs"], pool()["actions"], pool()["end_obs"])
    before = client.infer({"image": IMAGE}, "x")
    (session,) = srv.sessions.values()
    installs = session.context_installs
    ws_reply = client._ws
    too_many = pool(m=srv.meta.max_pool_size + 1, value=-0.5)
    ws_reply.send(pack({"type": "probe_clips", **too_many, "append": False}))
    reply = unpack(ws_reply.recv(timeout=10))
    assert reply["code"] == "too_large" and "max_pool_size" in reply["message"]
    assert session.pool_size == 4 and session.context_installs == installs
    np.testing.assert_array_equal(client.infer({"image": IMAGE}, "x"), before)
    client.close()


class PickyPolicy(ContextEchoPolicy):
    """set_context refuses pools whose first action is negative (a model-side refusal)."""

    def set_context(self, pool):
        if pool is not None and pool.actions[0, 0, 0] < 0:
            self.pool = "half-installed"
            raise ValueError("refused")
        super().set_context(pool)


def test_a_failed_install_restores_the_previous_context():
    policy = PickyPolicy(obs_shape=OBS_SHAPE, clip_steps=3)
    session = Session(policy, ServerMetadata.from_policy(policy.metadata()))
    session.handle({"type": "probe_clips", **pool(value=0.25)})
    with pytest.raises(ValueError, match="refused"):
        session.handle({"type": "probe_clips", **pool(value=-0.5)})
    assert session.pool_size == 4 and policy.pool.actions[0, 0, 0] == 0.25


# 5. pending probe actions are bounded ------------------------------------------------------
def test_a_streamed_clip_cannot_outgrow_clip_steps(server):
    srv, url = server
    ws = raw_session(url)
    action = np.zeros(7, np.float32)
    ask(ws, {"type": "probe_frame", "obs": IMAGE})
    for i in range(3):
        assert ask(ws, {"type": "probe_frame", "obs": IMAGE, "action": action})[
            "pending_actions"
        ] == (i + 1)
    reply = ask(ws, {"type": "probe_frame", "obs": IMAGE, "action": action})
    assert reply["code"] == "too_large" and "clip_steps" in reply["message"]
    r = ask(ws, {"type": "probe_frame", "obs": IMAGE, "action": action, "clip_end": True})
    assert r["code"] == "too_large"  # still 3 pending: a 4th action is refused either way
    ws.close()


def test_without_clip_steps_the_session_bound_applies():
    policy = ContextEchoPolicy(obs_shape=OBS_SHAPE, clip_steps=None)
    session = Session(policy, ServerMetadata.from_policy(policy.metadata()), None,
                      SessionLimits(max_clip_steps=50))  # fmt: skip
    session.handle({"type": "probe_frame", "obs": IMAGE})
    frame = {"type": "probe_frame", "obs": IMAGE, "action": np.zeros(7, np.float32)}
    for _ in range(50):
        session.handle(frame)
    with pytest.raises(LimitError, match="max_clip_steps"):
        session.handle(frame)
    with pytest.raises(LimitError, match="max_clip_steps"):
        session.handle({"type": "probe_clips", **pool(m=1, k=51)})


# 7. error replies are bounded and do not echo the input -----------------------------------
def test_error_replies_are_short_whatever_the_input(server):
    _, url = server
    ws = raw_session(url)
    keys = {("k" * 200) + str(i): 0 for i in range(4000)}
    frame = pack({"type": "metadata", **keys})
    ws.send(frame)
    raw = ws.recv(timeout=10)
    reply = unpack(raw)
    assert reply["code"] == "bad_request" and "4000 in all" in reply["message"]
    assert len(reply["message"]) <= MAX_ERROR_CHARS and len(raw) < 2 * MAX_ERROR_CHARS
    reply = ask(ws, msgpack.packb({"type": "metadata", **{str(i): 0 for i in range(10**5)}}))
    assert reply["code"] == "too_large" and "max_keys" in reply["message"]
    ws.close()


# 8. API key handling and the public-bind warning ------------------------------------------
def test_public_bind_without_a_key_warns(caplog):
    policy = ContextEchoPolicy(obs_shape=OBS_SHAPE)
    with caplog.at_level(logging.WARNING, logger="icwm.serve"):
        for key in (None, "k"):
            srv = PolicyServer(policy, ServerOptions(host="0.0.0.0", port=0, api_key=key))
            with ServerThread(srv):
                pass
    warnings = [r.getMessage() for r in caplog.records if "without an API key" in r.getMessage()]
    assert len(warnings) == 1 and "0.0.0.0" in warnings[0]


def test_api_key_from_file_env_or_flag(tmp_path, monkeypatch, caplog):
    from icwm.serve.commands import ServeConfig, resolve_api_key

    monkeypatch.delenv("ICWM_API_KEY", raising=False)
    assert resolve_api_key(ServeConfig()) is None
    monkeypatch.setenv("ICWM_API_KEY", "from-env")
    assert resolve_api_key(ServeConfig()) == "from-env"
    (tmp_path / "key").write_text("from-file\n")
    assert resolve_api_key(ServeConfig(api_key_file=str(tmp_path / "key"))) == "from-file"
    with pytest.raises(SystemExit, match="cannot read"):
        resolve_api_key(ServeConfig(api_key_file=str(tmp_path / "missing")))
    with caplog.at_level(logging.WARNING, logger="icwm.serve"):
        assert resolve_api_key(ServeConfig(api_key="flag")) == "flag"
    assert "visible" in caplog.text and "ps" in caplog.text


def test_openpi_style_api_key_header_is_accepted():
    srv = make_server(api_key="s3cret")
    with ServerThread(srv) as url:
        ws = raw_session(url, additional_headers={"Authorization": "Api-Key s3cret"})
        ws.close()
        with pytest.raises(InvalidStatus):
            raw_session(url, additional_headers={"Authorization": "Api-Key nope"})


# 9. the client tells a timeout from a disconnect ------------------------------------------
def test_client_timeout_does_not_reconnect_or_resend():
    policy = ContextEchoPolicy(obs_shape=OBS_SHAPE, clip_steps=3, delay_ms=3000)
    srv = PolicyServer(policy, ServerOptions(port=0, ping_interval_s=None))
    with ServerThread(srv) as url:
        client = PolicyClient(url, timeout_s=0.4)
        p = pool()
        client.send_pool(p["start_obs"], p["actions"], p["end_obs"])
        t0 = time.perf_counter()
        with pytest.raises(TimeoutError, match="not resent"):
            client.infer({"image": IMAGE}, "x")
        assert time.perf_counter() - t0 < 2.5  # raised at the timeout, not after a retry
        assert client.reconnects == 0 and client.timeouts == 1
        time.sleep(3.5)  # the server finishes the one request it got
        assert srv.stats["requests"] == 2  # probe_clips + one infer: nothing was resent
        client.timeout_s = 10
        assert client.infer({"image": IMAGE}, "x").shape == (5, 7)  # reconnects, replays
        assert client.reconnects == 1
        client.close()
