"""msgpack-numpy wire format: round trips, openpi byte layout, refusals."""

import time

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
        (_descriptor(dtype="i4,i4", data=b"\x00" * 8), "'i4,i4' is refused: only a plain dtype string"),
        (_descriptor(dtype="(1,1)u1"), "no shape, tuple or field list"),
        (_descriptor(dtype=b"2u1"), "'2u1' is refused"),
        (_descriptor(dtype="<f4 "), "only a plain dtype string"),
        (_descriptor(dtype="{'names': ['a']}"), "only a plain dtype string"),
        (_descriptor(dtype="f" * 33), "dtype of 33 bytes is refused: a dtype is a short string"),
        (_descriptor(dtype=b"u1," * 2**20), "dtype of 3145728 bytes is refused"),
        (_descriptor(dtype="notadtype"), "not a NumPy dtype"),
        (_descriptor(dtype="not-a-dtype"), "only a plain dtype string"),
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


def test_a_long_dtype_is_refused_by_the_scan_before_msgpack_copies_it():
    message = msgpack.packb({"x": _descriptor(dtype=b"u1," * 2**22)}, use_bin_type=True)  # 12 MiB
    with pytest.raises(wire.WireError, match="dtype of 12582912 bytes is refused"):
        wire.scan(message, wire.WireLimits(max_bin_len=2**25))
    with pytest.raises(wire.WireError, match="dtype of 12582912 bytes is refused"):  # unchecked: the parser's
        wire.unpackb(message, limits=None)
    # only the value of a map's *bin* key b"dtype" (a descriptor's) is a dtype: no false positives
    assert wire.unpackb(wire.packb({"dtype": "x" * 100})) == {"dtype": "x" * 100}
    assert wire.unpackb(msgpack.packb([b"dtype", b"x" * 100], use_bin_type=True)) == [b"dtype", b"x" * 100]
    assert (
        wire.unpackb(msgpack.packb({b"k": b"dtype", b"v": b"x" * 100}, use_bin_type=True))[b"v"] == b"x" * 100
    )


@pytest.mark.parametrize(
    "dtype", ["<f4", "|u1", "|b1", "<i8", ">f2", "<U3", "|S5", "<M8[ns]", "float32", "uint8"]
)
def test_plain_dtypes_pass_the_dtype_check(dtype):
    value = np.zeros(2, np.dtype(dtype))
    out = wire.unpackb(wire.packb(value))
    assert out.dtype == value.dtype and out.shape == (2,)
    raw = msgpack.packb({"x": _descriptor(data=value.tobytes(), dtype=dtype, shape=(2,))}, use_bin_type=True)
    assert wire.unpackb(raw)["x"].dtype == np.dtype(dtype)  # a dtype name, not only dtype.str


@pytest.mark.parametrize(
    "dtype",
    [
        "u1," * (2**16 // 3),  # a 64 KiB field list: np.dtype takes ~0.4 s on it here
        "(" + "1," * (2**15 - 3) + ")u1",  # a 64 KiB shape, parsed by np.dtype with ast.literal_eval
        b"u1," * (2**24 // 3),  # 16 MiB as bin (a str that long is over max_str_len already)
    ],
    ids=["64KiB-fields", "64KiB-shape", "16MiB-bin"],
)
def test_long_or_shaped_dtypes_are_refused_before_numpy_parses_them(dtype):
    message = msgpack.packb({"x": _descriptor(dtype=dtype)}, use_bin_type=True)
    best = float("inf")
    for _ in range(3):  # the best of 3: a loaded machine may preempt any single run
        t0 = time.thread_time()
        with pytest.raises(wire.WireError, match="is refused: a dtype is a short string"):
            wire.unpackb(message, wire.WireLimits(max_bin_len=2**25))
        best = min(best, time.thread_time() - t0)
    assert best < 0.05, best  # CPU seconds of the whole decode; np.dtype alone took 0.4 s at 64 KiB


@pytest.mark.parametrize(
    "data, match",
    [
        (b"\xc1", "malformed"),  # reserved byte
        (msgpack.packb([1, 2])[:-1], "malformed"),  # truncated
        (msgpack.packb(1) + b"\x01", "trailing"),
        (b"\x91" * 100_000, "max_depth=8"),  # refused by the scan before msgpack's own stack limit
        (msgpack.packb({(1, 2): 3}, use_bin_type=True), "malformed"),  # non-string map key
    ],
)
def test_unpack_rejects_malformed_msgpack(data, match):
    with pytest.raises(wire.WireError, match=match):
        wire.unpackb(data)


def test_decoded_arrays_are_read_only_views():
    out = wire.unpackb(wire.packb(np.zeros(3, np.uint8)))
    assert not out.flags.writeable


def test_unlimited_decoding_still_reports_msgpacks_own_stack_limit():
    with pytest.raises(wire.WireError, match="malformed"):
        wire.unpackb(b"\x91" * 100_000, limits=None)


# -- structural limits ----------------------------------------------------------------------------
LIMITS = wire.WireLimits(
    max_objects=64, max_depth=3, max_array_len=8, max_map_len=4, max_str_len=16, max_bin_len=32
)


def _count(obj) -> int:
    """msgpack values in obj, as scan counts them (map keys included)."""
    if isinstance(obj, dict):
        return 1 + sum(_count(k) + _count(v) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return 1 + sum(_count(v) for v in obj)
    return 1


@pytest.mark.parametrize(
    "obj, match",
    [
        (list(range(9)), "an array of 9 entries exceeds max_array_len=8"),
        ({str(i): i for i in range(5)}, "a map of 5 entries exceeds max_map_len=4"),
        ("x" * 17, "a str of 17 bytes exceeds max_str_len=16"),
        ({"k" * 17: 1}, "a str of 17 bytes exceeds max_str_len=16"),  # a long key
        (b"x" * 33, "a bin of 33 bytes exceeds max_bin_len=32"),
        ([[[[1]]]], "deeper than max_depth=3"),
        ([[0] * 8] * 8, "more than max_objects=64"),
        ([[{"a": None}] * 8] * 8, "max_objects=64"),  # many small maps
        (msgpack.ExtType(1, b"x"), "ext type"),
        ([msgpack.ExtType(1, msgpack.packb(msgpack.ExtType(2, b"")))], "ext type"),  # nested ext
    ],
)
def test_each_structural_limit_is_checked_before_decoding(obj, match):
    data = msgpack.packb(obj, use_bin_type=True)
    with pytest.raises(wire.WireLimitError, match=match):
        wire.scan(data, LIMITS)
    with pytest.raises(wire.WireLimitError, match=match):
        wire.unpackb(data, LIMITS)


def test_values_at_each_limit_pass_and_scan_counts_every_value():
    at_limits = [{"a" * 16: b"x" * 32, "b": [1.5, -3, None, True]}, [[1, 2, 3, 4, 5, 6, 7, 8]]]
    data = msgpack.packb(at_limits, use_bin_type=True)
    assert wire.scan(data, LIMITS) == _count(at_limits)
    assert wire.unpackb(data, LIMITS) == [
        {"a" * 16: b"x" * 32, "b": [1.5, -3, None, True]},
        [[1, 2, 3, 4, 5, 6, 7, 8]],
    ]


def test_default_limits_fit_a_real_request_with_a_wide_margin():
    request = {
        "images": {c: np.zeros((4, 224, 224, 3), np.uint8) for c in ("a", "b", "c", "d")},
        "prompt": "é" * 4096,  # the longest prompt the server accepts, 2 bytes per character
        "state": [0.5] * 1024,  # a state vector sent as a plain list
        "reset": True,
        "infer": True,
    }
    data = wire.packb(request)
    assert wire.scan(data, wire.WireLimits()) < 1100
    assert wire.unpackb(data)["images"]["d"].shape == (4, 224, 224, 3)


def test_every_msgpack_type_is_walked_like_msgpack_reads_it():
    rng = np.random.default_rng(0)
    values = [
        0,
        127,
        128,
        255,
        256,
        65535,
        65536,
        2**32,
        2**64 - 1,
        -1,
        -32,
        -33,
        -128,
        -129,
        -(2**15) - 1,
        -(2**31) - 1,
        -(2**63),
        1.5,
        np.float32(2.5).item(),
        None,
        True,
        False,
        "",
        "x" * 31,
        "x" * 32,
        "x" * 256,
        "x" * 65536,
        b"",
        b"y" * 256,
        b"y" * 65536,
        [],
        list(range(15)),
        list(range(16)),
        {},
        {str(i): i for i in range(15)},
        {str(i): i for i in range(16)},
    ]
    for _ in range(200):
        obj = [values[i] for i in rng.integers(0, len(values), rng.integers(1, 6))]
        data = msgpack.packb(obj, use_bin_type=True)
        limits = wire.WireLimits(max_array_len=70000, max_map_len=70000, max_str_len=70000, max_bin_len=70000)
        assert wire.scan(data, limits) == _count(obj)
        assert msgpack.unpackb(data, raw=False) == obj
    big = msgpack.packb(
        [list(range(2**16)), {str(i): 0 for i in range(2**16)}], use_bin_type=True
    )  # array32, map32
    assert wire.scan(big, wire.WireLimits(max_objects=2**20, max_array_len=2**17, max_map_len=2**17)) > 2**17


@pytest.mark.parametrize("seed", range(3))
def test_scan_agrees_with_msgpack_on_random_bytes(seed):
    rng = np.random.default_rng(seed)
    loose = wire.WireLimits(
        max_objects=10**6,
        max_depth=10**6,
        max_array_len=2**32,
        max_map_len=2**32,
        max_str_len=2**32,
        max_bin_len=2**32,
    )
    for _ in range(2000):
        data = rng.bytes(int(rng.integers(1, 24)))
        try:
            wire.scan(data, loose)
            scanned = None
        except wire.WireLimitError:
            continue  # ext types: refused by the scan, readable by msgpack
        except wire.WireError as err:
            scanned = err
        try:
            msgpack.unpackb(data, raw=False, strict_map_key=False)
            decoded = None
        except (UnicodeDecodeError, TypeError):
            continue  # well-formed structure, but invalid UTF-8 or an unhashable map key: msgpack's checks
        except (ValueError, msgpack.UnpackException) as err:
            decoded = err
        assert (scanned is None) == (decoded is None), (data, scanned, decoded)


def test_scan_work_is_bounded_by_max_objects_not_by_message_size():
    import time

    n = 16 * 2**20
    bombs = {
        "wide": b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n,  # 16M empty arrays: 5 s / 1.2 GB in msgpack
        "nested": (b"\xdc\x04\x00" + b"\x90" * 1024) * (n // 1027),  # many legal arrays; objects cap
        "deep": b"\x91" * n,
    }
    for name, data in bombs.items():
        t0 = time.perf_counter()
        with pytest.raises(wire.WireError):
            wire.unpackb(data, wire.WireLimits(max_bin_len=n))
        assert time.perf_counter() - t0 < 0.1, name
