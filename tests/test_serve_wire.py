"""msgpack-numpy wire format: round trips, openpi byte layout, refusals."""

import msgpack
import numpy as np
import pytest

from robot_dift.serve import wire


@pytest.mark.parametrize(
    "array",
    [
        np.arange(24, dtype=np.uint8).reshape(2, 3, 4),
        np.linspace(-1, 1, 7, dtype=np.float32),
        np.array(3.5, dtype=np.float64),  # 0-d
        np.zeros((0, 5), dtype=np.int16),  # empty
        np.array([True, False]),
        np.array(["ab", "c"]),
        np.arange(12, dtype=">i4").reshape(3, 4)[:, ::2],  # big-endian, non-contiguous
    ],
)
def test_round_trip_keeps_dtype_shape_and_values(array):
    out = wire.unpackb(wire.packb({"x": array, "nested": [array]}))
    for got in (out["x"], out["nested"][0]):
        assert got.dtype == array.dtype and got.shape == array.shape
        np.testing.assert_array_equal(got, array)


def test_numpy_scalars_round_trip():
    out = wire.unpackb(wire.packb([np.float32(1.25), np.int64(-3), np.bool_(True)]))
    assert [type(v) for v in out] == [np.float32, np.int64, np.bool_]
    assert out == [1.25, -3, True]


def test_layout_is_byte_identical_to_openpi():
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    # openpi_client.msgpack_numpy.pack_array writes exactly this map (bin keys, dtype.str, shape tuple)
    openpi = msgpack.packb(
        {"a": {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": "<f4", b"shape": (2, 3)}},
        use_bin_type=True,
    )
    assert wire.packb({"a": array}) == openpi


@pytest.mark.parametrize("bad", [np.array([object()], dtype=object), np.zeros(2, dtype=np.complex64)])
def test_pack_refuses_object_and_complex(bad):
    with pytest.raises(TypeError, match="refused"):
        wire.packb({"x": bad})


def test_pack_refuses_unknown_types_with_hint():
    class Thing:
        pass

    with pytest.raises(TypeError, match="Thing"):
        wire.packb(Thing())


def _descriptor(data=b"\x00" * 4, dtype="<f4", shape=(1,)):
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


@pytest.mark.parametrize(
    "descriptor, match",
    [
        (_descriptor(dtype="|O"), "refused"),
        (_descriptor(dtype="<c8", data=b"\x00" * 8), "refused"),
        (_descriptor(dtype="i4,i4", data=b"\x00" * 8), "refused"),
        (_descriptor(dtype="not-a-dtype"), "not a NumPy dtype"),
        (_descriptor(dtype=5), "must be a string"),
        (_descriptor(shape=(2,)), "needs 8"),
        (_descriptor(shape=(-1,)), "non-negative"),
        (_descriptor(shape="1"), "list of non-negative ints"),
        (_descriptor(data="text"), "bin"),
        (_descriptor(shape=(0, 2**63), data=b""), "not representable"),
        ({b"__ndarray__": True, b"data": b""}, "lacks"),
        ({b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}, "does not fit"),
    ],
)
def test_unpack_rejects_bad_descriptors(descriptor, match):
    with pytest.raises(wire.WireError, match=match):
        wire.unpackb(msgpack.packb({"x": descriptor}, use_bin_type=True))


@pytest.mark.parametrize(
    "data, match",
    [
        (b"\xc1", "malformed"),  # reserved byte
        (msgpack.packb([1, 2])[:-1], "malformed"),  # truncated
        (msgpack.packb(1) + b"\x01", "trailing"),
        (b"\x91" * 100_000, "malformed"),  # nesting deeper than msgpack's stack
        (msgpack.packb({(1, 2): 3}, use_bin_type=True), "malformed"),  # non-string map key
    ],
)
def test_unpack_rejects_malformed_msgpack(data, match):
    with pytest.raises(wire.WireError, match=match):
        wire.unpackb(data)


def test_decoded_arrays_are_read_only_views():
    out = wire.unpackb(wire.packb(np.zeros(3, np.uint8)))
    assert not out.flags.writeable
