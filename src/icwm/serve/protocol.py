"""Wire protocol between a policy server and a robot client: msgpack maps with numpy arrays.

Every message is one binary websocket frame holding a msgpack map with a ``"type"`` key.
Numpy arrays travel as a msgpack extension (code ``NDARRAY_EXT``) whose payload is itself a
msgpack array ``[dtype, shape, raw little-endian bytes]``; only plain numeric dtypes are
accepted, so a frame can never make the receiver build Python objects.

Conversation (server -> client first):

    server  metadata     {metadata: {...}, session_id, protocol_version}   on connect
    client  probe_clips  {start_obs [M,...obs], actions [M,K,7], end_obs [M,...obs], psi?}
    client  probe_frame  {obs [...obs], action? [7], clip_end?: bool}       frame by frame
    client  infer        {obs: {key: array}, instruction: str}
    client  reset        {clear_pool?: bool}
    client  metadata     {}                                                 ask again
    server  ok | actions | metadata | error                                 one per request

Each reply carries ``timing`` (milliseconds, measured on the server): ``server_ms`` from
receipt to reply, and where they apply ``context_ms`` (installing the pool),
``queue_ms`` (waiting for the shared model) and ``infer_ms`` (the policy call). Errors are
``{type: "error", message, request, traceback?}``; the traceback is only sent for server
faults, not for bad input. This module imports nothing heavier than numpy and msgpack so the
robot-side client can use it.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
NDARRAY_EXT = 42
MAX_NDIM = 8
# Plain numeric dtypes only (no object, string or void dtypes).
ALLOWED_DTYPES: frozenset[str] = frozenset(
    ["bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "uint64"]
    + ["float16", "float32", "float64"]
)
CLIENT_MESSAGE_TYPES: tuple[str, ...] = ("probe_clips", "probe_frame", "infer", "reset", "metadata")
SERVER_MESSAGE_TYPES: tuple[str, ...] = ("metadata", "ok", "actions", "error")


class ProtocolError(ValueError):
    """A message that cannot be decoded or does not follow the protocol (the peer's fault)."""


def _encode_ndarray(arr: np.ndarray) -> msgpack.ExtType:
    if arr.dtype.name not in ALLOWED_DTYPES:
        raise TypeError(
            f"cannot send an array of dtype {arr.dtype}; allowed: {sorted(ALLOWED_DTYPES)}"
        )
    # Little-endian, C-contiguous bytes; a no-op for the usual native arrays.
    data = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes(order="C")
    payload = msgpack.packb([arr.dtype.name, list(arr.shape), data], use_bin_type=True)
    return msgpack.ExtType(NDARRAY_EXT, payload)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _encode_ndarray(obj)
    if isinstance(obj, np.generic):  # numpy scalars -> plain Python numbers
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot pack an object of type {type(obj).__name__}")


def _decode_ndarray(payload: bytes) -> np.ndarray:
    try:
        dtype_name, shape, data = msgpack.unpackb(payload, raw=False)
    except Exception as e:
        raise ProtocolError(f"malformed ndarray payload: {e}") from None
    if not isinstance(dtype_name, str) or dtype_name not in ALLOWED_DTYPES:
        raise ProtocolError(
            f"ndarray dtype {dtype_name!r} not allowed; allowed: {sorted(ALLOWED_DTYPES)}"
        )
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        raise ProtocolError(f"ndarray shape must be up to {MAX_NDIM} non-negative ints: {shape}")
    if not isinstance(data, bytes):
        raise ProtocolError("ndarray data must be bytes")
    dtype = np.dtype(dtype_name).newbyteorder("<")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise ProtocolError(
            f"ndarray of dtype {dtype_name} and shape {tuple(shape)} needs {expected} bytes, "
            f"got {len(data)}"
        )
    # Copy so receivers get an ordinary writable native-endian array.
    return np.frombuffer(data, dtype=dtype).reshape(tuple(shape)).astype(dtype.newbyteorder("="))


def _ext_hook(code: int, payload: bytes) -> Any:
    if code != NDARRAY_EXT:
        raise ProtocolError(f"unknown msgpack extension type {code} (only {NDARRAY_EXT})")
    return _decode_ndarray(payload)


def pack(message: dict[str, Any]) -> bytes:
    """A message map -> bytes (numpy arrays and scalars are encoded)."""
    return msgpack.packb(message, default=_default, use_bin_type=True)


def unpack(data: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    """bytes -> a message map with a string ``type``; anything else is a ProtocolError."""
    if isinstance(data, str):
        raise ProtocolError("text frames are not part of the protocol; send binary msgpack")
    try:
        message = msgpack.unpackb(bytes(data), ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as e:
        raise ProtocolError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"a message must be a msgpack map, got {type(message).__name__}")
    if not isinstance(message.get("type"), str):
        raise ProtocolError("a message needs a string 'type' field")
    return message


def error_message(message: str, request: str | None = None, traceback: str | None = None):
    """The error frame a server sends instead of crashing."""
    out: dict[str, Any] = {"type": "error", "message": message, "request": request}
    if traceback:
        out["traceback"] = traceback
    return out


class ServerError(RuntimeError):
    """Raised on the client for an ``error`` frame; carries the server's message."""

    def __init__(self, message: str, request: str | None = None, traceback: str | None = None):
        super().__init__(message if not traceback else f"{message}\n--- server ---\n{traceback}")
        self.server_message = message
        self.request = request
        self.server_traceback = traceback
