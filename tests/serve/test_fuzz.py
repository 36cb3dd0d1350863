"""Fuzz the server with malformed and random messages (loopback 127.0.0.1 only, bounded in
count and time): it must answer every frame with a reply or a clean close, never classify
bad input as its own fault, keep every error typed, short and free of internals, and still
serve a valid session afterwards. Besides random values the frames include the hostile
shapes of issue 20: deep nesting, many arrays / keys, bad psi, runaway probe streams,
over-size pools, openpi ``__ndarray__`` maps, and bare openpi observations."""

from __future__ import annotations

import time

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from icwm.client import PolicyClient
from icwm.serve.echo_policy import expected_actions
from icwm.serve.protocol import ERROR_CODES, MAX_ERROR_CHARS, NDARRAY_EXT, pack, unpack
from icwm.types import ClipPool
from support.serve_testkit import OBS_SHAPE, PointRobot

MAX_MESSAGES = 400
MAX_SECONDS = 15.0
KINDS = ["probe_clips", "probe_frame", "infer", "reset", "metadata"]
FIELDS = [
    "obs",
    "instruction",
    "start_obs",
    "actions",
    "end_obs",
    "action",
    "clip_end",
    "psi",
    "append",
    "clear_pool",
    "image",
]
DTYPES = ["uint8", "float32", "float64", "int64", "bool", "float16"]


def random_array(rng: np.random.Generator) -> np.ndarray:
    if rng.random() < 0.5:  # near-valid shapes are the interesting ones
        base = [(16, 16, 3), (1, 16, 16, 3), (3, 7), (7,), (2, 3, 7), (16, 16), ()]
        shape = base[rng.integers(len(base))]
    else:
        shape = tuple(rng.integers(0, 5, rng.integers(0, 5)))
    arr = rng.normal(0, 2, shape).astype(DTYPES[rng.integers(len(DTYPES))])
    if arr.dtype.kind == "f" and arr.size and rng.random() < 0.2:
        arr.flat[0] = np.nan
    return arr


def random_value(rng: np.random.Generator, depth: int = 0):
    choice = rng.integers(10 if depth < 3 else 6)
    if choice == 0:
        return None
    if choice == 1:
        return bool(rng.integers(2))
    if choice == 2:
        return int(rng.integers(-(2**40), 2**40))
    if choice == 3:
        return float(rng.normal())
    if choice == 4:
        return "".join(chr(rng.integers(32, 0x3000)) for _ in range(rng.integers(0, 12)))
    if choice == 5:
        return random_array(rng)
    if choice == 6:
        return rng.bytes(int(rng.integers(0, 40)))
    if choice == 7:
        return [random_value(rng, depth + 1) for _ in range(rng.integers(0, 4))]
    if choice == 8:
        return {
            FIELDS[rng.integers(len(FIELDS))]: random_value(rng, depth + 1)
            for _ in range(rng.integers(0, 4))
        }
    return {"image": random_array(rng)}


def valid_message(rng: np.random.Generator) -> dict:
    image = np.zeros(OBS_SHAPE, np.uint8)
    action = np.zeros(7, np.float32)
    return [
        {
            "type": "probe_clips",
            "start_obs": image[None],
            "actions": np.zeros((1, 3, 7), np.float32),
            "end_obs": image[None],
            "psi": {},
            "append": False,
        },
        {"type": "probe_frame", "obs": image},
        {"type": "probe_frame", "obs": image, "action": action, "clip_end": True},
        {"type": "infer", "obs": {"image": image}, "instruction": "x"},
        {"type": "reset", "clear_pool": False},
        {"type": "metadata"},
    ][rng.integers(6)]


def mutated_message(rng: np.random.Generator) -> dict:
    """A valid message with one field replaced, removed or added: reaches deep checks."""
    message = valid_message(rng)
    keys = [k for k in message if k != "type"]
    op = rng.integers(3)
    if op == 0 and keys:
        message[keys[rng.integers(len(keys))]] = random_value(rng)
    elif op == 1 and keys:
        del message[keys[rng.integers(len(keys))]]
    else:
        message[FIELDS[rng.integers(len(FIELDS))]] = random_value(rng)
    if "obs" in message and isinstance(message["obs"], dict) and rng.random() < 0.5:
        message["obs"]["image"] = random_array(rng)
    return message


def nested_bytes(rng: np.random.Generator, depth: int) -> bytes:
    """msgpack of maps/lists nested ``depth`` deep (built as bytes: msgpack's packer stops
    at 512 levels)."""
    levels = [b"\x91" if rng.random() < 0.5 else b"\x81\xa6camera" for _ in range(depth)]
    return b"".join(levels) + b"\xc0"


def openpi_array(rng: np.random.Generator) -> dict:
    arr = random_array(rng)
    dtype = arr.dtype.str if rng.random() < 0.8 else ["|O", ">f4", "<U3", 7][rng.integers(4)]
    shape = list(arr.shape) if rng.random() < 0.8 else [int(rng.integers(-2, 2**40))]
    data = arr.tobytes() if rng.random() < 0.8 else rng.bytes(int(rng.integers(0, 9)))
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def hostile_frame(rng: np.random.Generator) -> bytes:
    """The frames of issue 20's measurements, in small sizes and random variants."""
    image = np.zeros(OBS_SHAPE, np.uint8)
    empty = msgpack.ExtType(NDARRAY_EXT, msgpack.packb(["float32", [0], b""]))
    kind = rng.integers(8)
    if kind == 0:  # deep nesting in psi: {"type": "probe_clips", "psi": ...}
        head = b"\x82\xa4type\xabprobe_clips\xa3psi"
        return head + nested_bytes(rng, int(rng.integers(5, 1500)))
    if kind == 1:
        message = {"type": "infer", "obs": {"image": [empty] * int(rng.integers(1000, 6000))}}
    elif kind == 2:
        message = {"type": "metadata", **{f"k{i}" * 5: 0 for i in range(rng.integers(10, 6000))}}
    elif kind == 3:
        bad = [float("nan"), float("inf"), "x", [1, 2], {"a": 1}, True, None][rng.integers(7)]
        field = ["azimuth_deg", "elevation_deg", "distance", "lookat"][rng.integers(4)]
        message = {"type": "probe_clips", "start_obs": image[None], "end_obs": image[None],
                   "actions": np.zeros((1, 3, 7), np.float32),
                   "psi": {"camera": {field: bad}}}  # fmt: skip
    elif kind == 4:  # a probe stream that never ends its clip
        message = {"type": "probe_frame", "obs": image, "action": np.zeros(7, np.float32)}
    elif kind == 5:  # an over-size pool, replacing or appending
        m = int(rng.integers(250, 300))
        message = {"type": "probe_clips", "start_obs": np.zeros((m, *OBS_SHAPE), np.uint8),
                   "actions": np.zeros((m, 3, 7), np.float32), "append": bool(rng.integers(2)),
                   "end_obs": np.zeros((m, *OBS_SHAPE), np.uint8)}  # fmt: skip
    elif kind == 6:  # openpi-format arrays inside an icwm request
        message = {"type": "infer", "obs": {"image": openpi_array(rng)}, "instruction": "x"}
    else:  # long strings and odd keys
        message = {"type": "infer", "instruction": "y" * int(rng.integers(900, 70000)),
                   "obs": {"image": image}, ("z" * 300): 1}  # fmt: skip
    return pack(message)


def check_reply(reply: dict) -> None:
    assert reply["type"] in ("ok", "actions", "metadata", "error")
    if reply["type"] == "error":
        assert reply["message"] and reply["code"] in ERROR_CODES
        assert reply["code"] != "server_fault", reply
        assert len(reply["message"]) <= MAX_ERROR_CHARS and "traceback" not in reply
        assert "Traceback" not in reply["message"] and ".py" not in reply["message"]


def random_frame(rng: np.random.Generator) -> bytes | str:
    if rng.random() < 0.3:
        return hostile_frame(rng)
    kind = rng.integers(12)
    if kind >= 8:
        return pack(mutated_message(rng))
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 200)))  # not msgpack (mostly)
    if kind == 1:
        return "text " + str(rng.integers(1000))
    if kind == 2:  # an ndarray extension with a random payload or a foreign ext code
        code = NDARRAY_EXT if rng.random() < 0.7 else int(rng.integers(0, 127))
        ext = msgpack.ExtType(code, rng.bytes(int(rng.integers(0, 30))))
        return msgpack.packb({"type": "infer", "obs": {"image": ext}, "instruction": "x"})
    if kind == 3:  # a valid message cut short
        good = pack(
            {"type": "infer", "obs": {"image": np.zeros(OBS_SHAPE, np.uint8)}, "instruction": "x"}
        )
        return good[: int(rng.integers(0, len(good)))]
    if kind == 4:
        return pack(random_value(rng))  # any value, usually not a map with a type
    message = {"type": KINDS[rng.integers(len(KINDS))] if rng.random() < 0.9 else "zz"}
    for _ in range(rng.integers(0, 5)):
        message[FIELDS[rng.integers(len(FIELDS))]] = random_value(rng)
    return pack(message)


def test_server_survives_random_and_malformed_messages(server):
    srv, url = server
    rng = np.random.default_rng(1234)
    ws = connect(url, proxy=None, compression=None)
    ws.recv(timeout=5)
    sent = replies = closes = 0
    t_end = time.monotonic() + MAX_SECONDS
    while sent < MAX_MESSAGES and time.monotonic() < t_end:
        frame = random_frame(rng)
        try:
            ws.send(frame)
            reply = unpack(ws.recv(timeout=5))
            check_reply(reply)
            replies += 1
        except ConnectionClosed:  # allowed: a clean close; reconnect and go on
            closes += 1
            ws = connect(url, proxy=None, compression=None)
            ws.recv(timeout=5)
        sent += 1
    ws.close()
    assert sent >= 100 and replies >= sent - closes - 1
    assert srv.stats["faults"] == 0, "bad input was treated as a server fault"
    # A well-behaved robot is still served correctly.
    client = PolicyClient(url)
    client.probe(PointRobot(), n_probes=3, seed=0)
    obs = np.full(OBS_SHAPE, 100, np.uint8)
    pool = next(s.pool() for s in srv.sessions.values() if s.pool_size)
    np.testing.assert_allclose(
        client.infer({"image": obs}, "go"),
        expected_actions(ClipPool(pool.start_obs, pool.actions, pool.end_obs, {}), obs, 5),
        atol=1e-6,
    )
    client.close()


def test_server_survives_random_openpi_observations(server):
    """Bare openpi maps (random keys, values and __ndarray__ maps): a reply or a text error."""
    srv, url = server
    rng = np.random.default_rng(99)
    ws = connect(url, proxy=None, compression=None)
    ws.recv(timeout=5)
    keys = ["observation/image", "observation/state", "prompt", "observation/wrist_image"]
    for i in range(150):
        obs = {k: random_value(rng) for k in keys if rng.random() < 0.6}
        if rng.random() < 0.5:
            obs["observation/image"] = openpi_array(rng) if rng.random() < 0.5 else (
                np.full(OBS_SHAPE, i, np.uint8))  # fmt: skip
        if rng.random() < 0.5:
            obs["prompt"] = "reach"
        obs.pop("type", None)
        ws.send(msgpack.packb(obs, default=lambda o: openpi_array(rng)))
        reply = ws.recv(timeout=5)
        if isinstance(reply, str):
            assert reply.startswith("icwm serve error [") and "server_fault" not in reply
            assert len(reply) <= MAX_ERROR_CHARS + 40
        else:
            assert "actions" in msgpack.unpackb(reply)
    ws.close()
    assert srv.stats["faults"] == 0
