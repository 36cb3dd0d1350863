import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from icwm.serve.protocol import ALLOWED_DTYPES, NDARRAY_EXT, ProtocolError, pack, unpack

dtypes = st.sampled_from(sorted(ALLOWED_DTYPES)).map(np.dtype)


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)))
def test_arrays_roundtrip_exactly(arr):
    out = unpack(pack({"type": "x", "a": arr, "nested": {"b": [arr]}}))
    for got in (out["a"], out["nested"]["b"][0]):
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)
        assert got.flags.writeable


def test_big_endian_and_non_contiguous_arrays_arrive_native():
    big = np.arange(12, dtype=">f4").reshape(3, 4)
    got = unpack(pack({"type": "x", "a": big[:, ::2]}))["a"]
    np.testing.assert_array_equal(got, big[:, ::2])
    assert got.dtype == np.float32 and got.dtype.isnative


def test_numpy_scalars_and_tuples_become_plain_values():
    out = unpack(pack({"type": "x", "f": np.float32(1.5), "i": np.int64(3), "t": (1, 2)}))
    assert out == {"type": "x", "f": 1.5, "i": 3, "t": [1, 2]}


def test_object_arrays_cannot_be_sent():
    with pytest.raises(TypeError, match="dtype object"):
        pack({"type": "x", "a": np.array([object()])})


def _ext(dtype, shape, data):
    payload = msgpack.packb([dtype, shape, data], use_bin_type=True)
    return msgpack.packb({"type": "x", "a": msgpack.ExtType(NDARRAY_EXT, payload)})


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        (b"\xc1\xc1\xc1", "not a msgpack message"),
        (b"", "not a msgpack message"),
        (msgpack.packb([1, 2]), "must be a msgpack map"),
        (msgpack.packb({"kind": "infer"}), "string 'type'"),
        (msgpack.packb({"type": 5}), "string 'type'"),
        (msgpack.packb({1: 2, "type": "x"}), "not a msgpack message"),
        (msgpack.packb({"type": "x", "a": msgpack.ExtType(7, b"")}), "extension type 7"),
        (_ext("float32", [2, 2], b"\x00" * 15), "needs 16 bytes, got 15"),
        (_ext("object", [1], b"\x00" * 8), "dtype 'object' not allowed"),
        (_ext("float32", [-1], b""), "non-negative ints"),
        (_ext("float32", [1] * 9, b"\x00" * 4), "up to 8"),
        (_ext("uint8", [True], b"\x00"), "non-negative ints"),
        (msgpack.packb({"type": "x", "a": msgpack.ExtType(NDARRAY_EXT, b"\xc1")}), "malformed"),
        ("a text frame", "text frames"),
    ],
)
def test_malformed_input_raises_protocol_error_naming_the_problem(raw, match):
    with pytest.raises(ProtocolError, match=match):
        unpack(raw)
