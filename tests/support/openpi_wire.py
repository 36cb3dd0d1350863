"""openpi-client's msgpack wire format, written independently of ``icwm.serve``, so the
tests can talk to the server as an unmodified openpi client would."""

from __future__ import annotations

import msgpack
import numpy as np


def openpi_pack(obj) -> bytes:
    """openpi-client's wire format: arrays as {__ndarray__, data, dtype (dtype.str), shape}."""

    def default(o):
        if isinstance(o, np.ndarray):
            return {b"__ndarray__": True, b"data": o.tobytes(), b"dtype": o.dtype.str,
                    b"shape": o.shape}  # fmt: skip
        if isinstance(o, np.generic):
            return {b"__npgeneric__": True, b"data": o.item(), b"dtype": o.dtype.str}
        return o

    return msgpack.packb(obj, default=default)


def openpi_unpack(raw: bytes):
    def hook(d):
        if b"__ndarray__" in d:
            return np.ndarray(buffer=d[b"data"], dtype=np.dtype(d[b"dtype"]), shape=d[b"shape"])
        return d

    return msgpack.unpackb(raw, object_hook=hook)
