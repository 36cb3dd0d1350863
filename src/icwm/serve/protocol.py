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
``{type: "error", code, message, request}`` with ``code`` in ``ERROR_CODES``, at most
``MAX_ERROR_CHARS`` long; a server fault never carries a traceback or a path (those go to
the server's log, under the id the message names).

``decode`` also accepts arrays in openpi-client's ``__ndarray__`` map format, and every
decode is bounded by ``DecodeLimits`` (arrays, elements, keys, list items, depth). This
module imports nothing heavier than numpy and msgpack so the robot-side client can use it.
"""

from __future__ import annotations

import dataclasses
import math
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
# bad_request: the client's fault; too_large: over a cost bound; busy: over a capacity
# bound (try later); server_fault: the server's fault (details only in the server log).
ERROR_CODES: tuple[str, ...] = ("bad_request", "too_large", "busy", "server_fault")
MAX_ERROR_CHARS = 1000


class ProtocolError(ValueError):
    """A message that cannot be decoded or does not follow the protocol (the peer's fault)."""

    code = "bad_request"


class LimitError(ProtocolError):
    """A message or session over one of the server's cost bounds."""

    code = "too_large"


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


def _check_shape(shape: Any) -> tuple[int, ...]:
    if (
        not isinstance(shape, (list, tuple))
        or len(shape) > MAX_NDIM
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in shape)
    ):
        raise ProtocolError(
            f"ndarray shape must be up to {MAX_NDIM} non-negative ints: {_short(shape)}"
        )
    return tuple(shape)


def _array_from(dtype: np.dtype, shape: tuple[int, ...], data: Any) -> np.ndarray:
    if not isinstance(data, bytes):
        raise ProtocolError("ndarray data must be bytes")
    expected = math.prod(shape) * dtype.itemsize  # exact: no int64 overflow
    if len(data) != expected:
        raise ProtocolError(
            f"ndarray of dtype {dtype.name} and shape {shape} needs {expected} bytes, "
            f"got {len(data)}"
        )
    # Copy so receivers get an ordinary writable native-endian array.
    return np.frombuffer(data, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def _decode_ndarray(payload: bytes) -> np.ndarray:
    try:
        dtype_name, shape, data = msgpack.unpackb(payload, raw=False)
    except Exception as e:
        raise ProtocolError(f"malformed ndarray payload: {_short(e)}") from None
    if not isinstance(dtype_name, str) or dtype_name not in ALLOWED_DTYPES:
        raise ProtocolError(
            f"ndarray dtype {_short(dtype_name)} not allowed; allowed: {sorted(ALLOWED_DTYPES)}"
        )
    return _array_from(np.dtype(dtype_name).newbyteorder("<"), _check_shape(shape), data)


# openpi-client's msgpack_numpy format: {b"__ndarray__": True, b"data", b"dtype", b"shape"}
# with numpy's dtype.str ("<f4", "|u1"); little-endian only, same dtypes as above.
OPENPI_DTYPES: dict[str, str] = {np.dtype(n).newbyteorder("<").str: n for n in ALLOWED_DTYPES} | {
    np.dtype(n).newbyteorder("=").str: n for n in ALLOWED_DTYPES if np.dtype(n).itemsize == 1
}


def _decode_openpi_array(obj: dict) -> np.ndarray:
    dtype_str = obj.get(b"dtype")
    if not isinstance(dtype_str, str) or dtype_str not in OPENPI_DTYPES:
        raise ProtocolError(
            f"__ndarray__ dtype {_short(dtype_str)} not allowed; allowed: {sorted(OPENPI_DTYPES)}"
        )
    shape = _check_shape(obj.get(b"shape"))
    return _array_from(np.dtype(dtype_str), shape, obj.get(b"data"))


@dataclasses.dataclass(frozen=True)
class DecodeLimits:
    """What one message may cost to decode, on top of the frame's byte limit: every bound
    is checked while msgpack builds the message, so a hostile frame stops early."""

    max_arrays: int = 1024  # ndarrays in one message, all together
    max_elements: int = 2**26  # array elements in one message, all arrays together
    max_keys: int = 4096  # map entries in one message, all maps together
    max_items: int = 65536  # list items in one message, all lists together
    max_depth: int = 12  # nesting of maps and lists
    max_str_chars: int = 65536  # one string


class _Budget:
    """msgpack hooks that count what a message costs and raise LimitError past a bound."""

    def __init__(self, limits: DecodeLimits):
        self.limits = limits
        self.arrays = self.elements = self.keys = self.items = 0

    def _count(self, what: str, n: int) -> None:
        total = getattr(self, what) + n
        setattr(self, what, total)
        bound = getattr(self.limits, f"max_{what}")
        if total > bound:
            raise LimitError(f"message has more than {bound} {what} (limit max_{what})")

    def _array(self, arr: np.ndarray) -> np.ndarray:
        self._count("elements", arr.size)
        return arr

    def ext(self, code: int, payload: bytes) -> Any:
        if code != NDARRAY_EXT:
            raise ProtocolError(f"unknown msgpack extension type {code} (only {NDARRAY_EXT})")
        self._count("arrays", 1)
        return self._array(_decode_ndarray(payload))

    def map(self, obj: dict) -> Any:
        self._count("keys", len(obj))
        if b"__ndarray__" in obj:
            self._count("arrays", 1)
            return self._array(_decode_openpi_array(obj))
        if b"__npgeneric__" in obj:  # an openpi numpy scalar -> a plain number
            value = obj.get(b"data")
            if not isinstance(value, (bool, int, float)):
                raise ProtocolError("__npgeneric__ data must be a number")
            return value
        return obj

    def list(self, obj: list) -> Any:
        self._count("items", len(obj))
        return obj


_MSGPACK_LIMITS = {
    "max_array_len": ("max_items", "list"),
    "max_map_len": ("max_keys", "map"),
    "max_str_len": ("max_str_chars", "string"),
}


def _check_depth(message: Any, max_depth: int) -> None:
    """Iterative (a deep message cannot exhaust the Python stack)."""
    stack = [(message, 0)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict):
            children = value.values()
        elif isinstance(value, list):
            children = value
        else:
            continue
        if depth >= max_depth:
            raise LimitError(f"message nested deeper than {max_depth} levels (limit max_depth)")
        stack.extend((c, depth + 1) for c in children)


def pack(message: dict[str, Any]) -> bytes:
    """A message map -> bytes (numpy arrays and scalars are encoded)."""
    return msgpack.packb(message, default=_default, use_bin_type=True)


def _openpi_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in ALLOWED_DTYPES:
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str,
                b"shape": list(arr.shape)}  # fmt: skip
    return _default(obj)


def pack_openpi(message: dict[str, Any]) -> bytes:
    """A map -> bytes with arrays as openpi-client's ``__ndarray__`` maps."""
    return msgpack.packb(message, default=_openpi_default, use_bin_type=True)


def decode(data: bytes | bytearray | memoryview | str, limits: DecodeLimits | None = None):
    """bytes -> a msgpack map, arrays in either encoding decoded, within ``limits``."""
    if isinstance(data, str):
        raise ProtocolError("text frames are not part of the protocol; send binary msgpack")
    lim = limits or DecodeLimits()
    budget = _Budget(lim)
    try:
        message = msgpack.unpackb(
            bytes(data), ext_hook=budget.ext, object_hook=budget.map, list_hook=budget.list,
            raw=False, strict_map_key=True, max_str_len=lim.max_str_chars,
            max_array_len=lim.max_items, max_map_len=lim.max_keys,
        )  # fmt: skip
    except ProtocolError:
        raise
    except Exception as e:
        for theirs, ours in _MSGPACK_LIMITS.items():  # msgpack's own per-object checks
            if theirs in str(e):
                raise LimitError(f"message has a {ours[1]} over the limit {ours[0]}") from None
        raise ProtocolError(f"not a msgpack message ({type(e).__name__}: {_short(e)})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"a message must be a msgpack map, got {type(message).__name__}")
    _check_depth(message, lim.max_depth)
    return message


def unpack(data: bytes | bytearray | memoryview | str, limits: DecodeLimits | None = None):
    """bytes -> a message map with a string ``type``; anything else is a ProtocolError."""
    message = decode(data, limits)
    if not isinstance(message.get("type"), str):
        raise ProtocolError("a message needs a string 'type' field")
    return message


def _cut(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short(value: Any, limit: int = 80) -> str:
    """repr of untrusted input (str of an exception), cut short: error replies never
    echo much of the input."""
    return _cut(str(value) if isinstance(value, BaseException) else repr(value), limit)


def short_names(keys: Any, limit: int = 8) -> list[str]:
    """At most ``limit`` of ``keys`` (each cut short), for error messages."""
    keys = list(keys)
    names = sorted(_cut(str(k), 40) for k in keys[: limit + 1])
    return names[:limit] + ([f"... ({len(keys)} in all)"] if len(keys) > limit else [])


def error_message(message: str, request: str | None = None, code: str = "bad_request"):
    """The error frame a server sends instead of crashing: typed, at most MAX_ERROR_CHARS."""
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}; valid: {list(ERROR_CODES)}")
    if len(message) > MAX_ERROR_CHARS:
        message = message[: MAX_ERROR_CHARS - 3] + "..."
    request = request if isinstance(request, str) and len(request) <= 40 else None
    return {"type": "error", "code": code, "message": message, "request": request}


class ServerError(RuntimeError):
    """Raised on the client for an ``error`` frame; carries the server's message."""

    def __init__(self, message: str, request: str | None = None, code: str = "bad_request"):
        super().__init__(f"[{code}] {message}")
        self.server_message = message
        self.request = request
        self.code = code
