"""The wire format: msgpack with NumPy arrays, byte-compatible with openpi-client.

openpi's `openpi_client.msgpack_numpy` encodes an array as the map
    {b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": <dtype.str, e.g. "|u1", "<f4">,
     b"shape": <tuple of ints>}
and a NumPy scalar as {b"__npgeneric__": True, b"data": <python scalar>, b"dtype": <dtype.str>}.
The keys are msgpack *bin* (bytes), never str, so they cannot collide with user keys. This module
writes exactly that layout and reads it back; no pickle is ever involved, and object, void
(structured) and complex dtypes are refused in both directions, as openpi refuses them.

Unlike openpi's decoder, `unpackb` checks every array descriptor (dtype string, shape, byte count)
and raises `WireError` naming the problem, so a server can answer a malformed message instead of
crashing on it. Decoded arrays are read-only views of the message buffer (as in openpi); copy
before writing into them.

Dtype strings. A dtype is a short plain string (`dtype.str`, or a name such as "float32"): at most
`MAX_DTYPE_CHARS` characters matching `[<>|=]?letter alnum*` with an optional `[unit]`, checked
before NumPy sees it (a longer one already by `scan`, before msgpack copies it). NumPy also parses
shapes, tuples and field lists in a dtype string ("(1,1)u1", "u1,u1"), in time that grows with
the string and holding the GIL (1-2 s for 64 KiB and minutes for 16 MiB on a loaded 2-core
machine: docs/measured/server_hardening.md); those are refused by their length and form, in ~0.1 ms.

Structural limits (`WireLimits`). A message's byte size says little about what decoding it costs:
16 MiB of 1-byte empty arrays decode into 16M Python lists (~5 s and ~1.2 GB here), and msgpack
holds the GIL throughout, so a worker thread alone would not protect other connections. Before
msgpack builds a single object, `scan` walks the message's headers (no objects built, str/bin
payloads skipped by length) and refuses it as soon as it exceeds any limit: the total number of
values (`max_objects`, map keys included), the nesting depth (`max_depth`; msgpack has no depth
option), one array's or map's length, one str's or bin's byte length; ext types are refused (openpi
never sends them). The walk stops after at most `max_objects` values, so refusing a hostile message
costs ~1 ms however it is built; a message that passes decodes into at most `max_objects` Python
objects plus its bin payloads. The same limits are handed to msgpack's own `max_*_len` checks.
The defaults fit a request of a few cameras of (h, w, 3) or (To, h, w, 3) uint8, a prompt, a state
vector (as an array, or a list of up to 1024 numbers) and flags with a wide margin: such a request
holds ~60 values at depth 4.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

NDARRAY_KEY = b"__ndarray__"
NPGENERIC_KEY = b"__npgeneric__"
REFUSED_DTYPE_KINDS = ("O", "V", "c")  # object, void/structured, complex: as openpi_client refuses
MAX_NDIM = 32  # NumPy's own limit (NPY_MAXDIMS) in 1.x; larger shapes are refused as malformed
MAX_DTYPE_CHARS = 32  # the longest dtype.str of an allowed dtype is 7 ("<M8[ns]"); names such as "float32"
# A plain dtype: optional byte order, a type code or name, an optional datetime unit. No "(", ",", ":"
# or digits first, so no shape, tuple, field list or dict ever reaches np.dtype.
_PLAIN_DTYPE = re.compile(r"[<>|=]?[A-Za-z][A-Za-z0-9]*(?:\[[A-Za-z0-9]+\])?")


class WireError(ValueError):
    """A message that is not valid msgpack-numpy; the text names what is wrong."""


class WireLimitError(WireError):
    """A message over one of the structural limits (`WireLimits`), refused before it was decoded."""


@dataclass(frozen=True)
class WireLimits:
    """Structural limits checked before decoding (`scan`) and by msgpack while decoding."""

    max_objects: int = 4096  # msgpack values in the whole message, map keys and array items included
    max_depth: int = 8  # arrays / maps nested inside each other (a request needs 4)
    max_array_len: int = 1024  # items of one array (a state vector sent as a list; an ndarray shape)
    max_map_len: int = 256  # entries of one map (request keys, cameras)
    max_str_len: int = 65536  # bytes of one str (the prompt, up to 4096 characters of UTF-8, and keys)
    max_bin_len: int = 64 * 2**20  # bytes of one bin (image data); the server sets its max_message_bytes

    def __post_init__(self) -> None:
        for name in (
            "max_objects",
            "max_depth",
            "max_array_len",
            "max_map_len",
            "max_str_len",
            "max_bin_len",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")

    def msgpack_kwargs(self) -> dict[str, int]:
        return {
            "max_array_len": self.max_array_len,
            "max_map_len": self.max_map_len,
            "max_str_len": self.max_str_len,
            "max_bin_len": self.max_bin_len,
            "max_ext_len": 0,
        }


DEFAULT_LIMITS = WireLimits()

# msgpack type byte -> (kind, size of the length field or of the fixed payload); see the msgpack spec
_FIXED, _STR, _BIN, _EXT, _ARRAY, _MAP, _BAD = range(7)


def _type_table() -> list[tuple[int, int]]:
    table = [(_BAD, 0)] * 256
    for b in range(0x00, 0x80):
        table[b] = (_FIXED, 0)  # positive fixint
    for b in range(0xE0, 0x100):
        table[b] = (_FIXED, 0)  # negative fixint
    for b in (0xC0, 0xC2, 0xC3):
        table[b] = (_FIXED, 0)  # nil, false, true
    for b, n in ((0xCA, 4), (0xCB, 8), (0xCC, 1), (0xCD, 2), (0xCE, 4), (0xCF, 8)):
        table[b] = (_FIXED, n)  # float32/64, uint8..64
    for b, n in ((0xD0, 1), (0xD1, 2), (0xD2, 4), (0xD3, 8)):
        table[b] = (_FIXED, n)  # int8..64
    for b, n in ((0xD9, 1), (0xDA, 2), (0xDB, 4)):
        table[b] = (_STR, n)
    for b, n in ((0xC4, 1), (0xC5, 2), (0xC6, 4)):
        table[b] = (_BIN, n)
    for b in (0xC7, 0xC8, 0xC9, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8):
        table[b] = (_EXT, 0)
    table[0xDC], table[0xDD] = (_ARRAY, 2), (_ARRAY, 4)
    table[0xDE], table[0xDF] = (_MAP, 2), (_MAP, 4)
    return table


_TYPES = _type_table()


def scan(data: bytes | bytearray | memoryview, limits: WireLimits = DEFAULT_LIMITS) -> int:
    """Walk the msgpack headers of `data` without building objects; returns the number of values.

    Raises `WireLimitError` at the first value over a limit and `WireError` on bytes that are not
    msgpack (reserved byte, truncation). Work is bounded by `limits.max_objects`, not by len(data).
    The value of a bin map key b"dtype" (an ndarray descriptor's) longer than `MAX_DTYPE_CHARS` is
    refused here too, so msgpack never copies a long dtype string out of the message.
    """
    view = memoryview(data).cast("B")
    end = len(view)
    pos = 0
    objects = 0
    pending = [1]  # values still to read in each open container; the root holds one value
    in_map = [False]  # whether each open container is a map (its values alternate key, value)
    dtype_next = False  # the previous value was a map's bin key b"dtype": this one is its value
    while pending:
        if pending[-1] == 0:
            pending.pop()
            in_map.pop()
            continue
        is_key = in_map[-1] and pending[-1] % 2 == 0
        pending[-1] -= 1
        is_dtype, dtype_next = dtype_next, False
        if pos >= end:
            raise WireError(f"malformed msgpack (truncated at byte {pos})")
        objects += 1
        if objects > limits.max_objects:
            raise WireLimitError(
                f"message holds more than max_objects={limits.max_objects} msgpack values "
                f"(a request needs ~60); refused before decoding"
            )
        b = view[pos]
        pos += 1
        kind, size = _TYPES[b]
        if kind == _FIXED:
            pos += size
            continue
        if 0x80 <= b <= 0x9F:  # fixmap / fixarray
            kind, n = (_MAP, b & 0x0F) if b <= 0x8F else (_ARRAY, b & 0x0F)
        elif 0xA0 <= b <= 0xBF:  # fixstr
            kind, n = _STR, b & 0x1F
        elif kind == _BAD:
            raise WireError(f"malformed msgpack (reserved type byte 0x{b:02x} at byte {pos - 1})")
        elif kind == _EXT:
            raise WireLimitError(
                f"msgpack ext type (byte 0x{b:02x} at {pos - 1}) is not part of the protocol"
            )
        else:
            if pos + size > end:
                raise WireError(f"malformed msgpack (truncated at byte {pos})")
            n = int.from_bytes(view[pos : pos + size], "big")
            pos += size
        if kind == _STR or kind == _BIN:
            if is_dtype and n > MAX_DTYPE_CHARS:
                raise _long_dtype(n, "bytes")
            limit, what = (limits.max_str_len, "str") if kind == _STR else (limits.max_bin_len, "bin")
            if n > limit:
                raise WireLimitError(f"a {what} of {n} bytes exceeds max_{what}_len={limit}")
            dtype_next = is_key and kind == _BIN and n == 5 and view[pos : pos + 5] == b"dtype"
            pos += n
            continue
        limit, what = (limits.max_array_len, "array") if kind == _ARRAY else (limits.max_map_len, "map")
        if n > limit:
            raise WireLimitError(
                f"a{'n' if what == 'array' else ''} {what} of {n} entries exceeds max_{what}_len={limit}"
            )
        if len(pending) > limits.max_depth:
            raise WireLimitError(f"containers nested deeper than max_depth={limits.max_depth}")
        pending.append(n if kind == _ARRAY else 2 * n)
        in_map.append(kind == _MAP)
    if pos > end:
        raise WireError(f"malformed msgpack (truncated: {pos - end} bytes missing)")
    if pos < end:
        raise WireError("message holds more than one msgpack object (trailing bytes)")
    return objects


def cut(text: str, limit: int) -> str:
    """`text` cut to at most `limit` characters ("..." marks a cut)."""
    return text if len(text) <= limit else text[: max(0, limit - 3)] + "..."


def short_repr(value: Any, limit: int = 48) -> str:
    """repr(value) cut to `limit` characters, so an error message never echoes a large input."""
    if isinstance(value, (str, bytes, bytearray, list, tuple)):
        value = value[: limit + 1]  # never repr a huge container in full
    return cut(repr(value), limit)


def _pack_default(obj: Any) -> Any:
    """msgpack `default` hook: NumPy arrays and scalars -> openpi descriptor maps."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in REFUSED_DTYPE_KINDS:
        raise TypeError(
            f"cannot send an array of dtype {obj.dtype} (kind {obj.dtype.kind!r}); "
            f"object, structured and complex dtypes are refused: use bool, integer, float or str arrays"
        )
    if isinstance(obj, np.ndarray):
        return {
            NDARRAY_KEY: True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        return {NPGENERIC_KEY: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(
        f"cannot send an object of type {type(obj).__module__}.{type(obj).__qualname__}; "
        f"allowed: dict, list, tuple, str, bytes, int, float, bool, None, numpy arrays and scalars "
        f"(convert torch tensors with .cpu().numpy())"
    )


def packb(obj: Any) -> bytes:
    """Encode `obj` (nested dicts/lists of plain values and NumPy arrays) as msgpack bytes."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def _long_dtype(n: int, unit: str) -> WireError:
    return WireError(
        f"ndarray dtype of {n} {unit} is refused: a dtype is a short string like '<f4' or '|u1' "
        f"(at most {MAX_DTYPE_CHARS} characters)"
    )


def _parse_dtype(raw: Any) -> np.dtype:
    """A NumPy dtype from a descriptor's dtype string; its length and form are checked first, since
    np.dtype's parse of shapes, tuples and field lists costs time that grows with the string."""
    if not isinstance(raw, (str, bytes)):
        raise WireError(f"ndarray dtype must be a string like '<f4', got {type(raw).__name__}")
    if len(raw) > MAX_DTYPE_CHARS:  # unpackb's scan refuses these first; this is for limits=None
        raise _long_dtype(len(raw), "bytes" if isinstance(raw, bytes) else "characters")
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not _PLAIN_DTYPE.fullmatch(raw):
        raise WireError(
            f"ndarray dtype {short_repr(raw)} is refused: only a plain dtype string like '<f4', '|u1' "
            f"or '<U8' is allowed (no shape, tuple or field list)"
        )
    try:
        dtype = np.dtype(raw)
    except (TypeError, ValueError, SyntaxError) as err:
        raise WireError(
            f"ndarray dtype {short_repr(raw)} is not a NumPy dtype ({cut(str(err), 120)})"
        ) from None
    if dtype.kind in REFUSED_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(
            f"ndarray dtype {short_repr(raw)} (kind {dtype.kind!r}) is refused: object, structured and complex"
        )
    return dtype


def _parse_shape(raw: Any) -> tuple[int, ...]:
    if not isinstance(raw, (list, tuple)):
        raise WireError(f"ndarray shape must be a list of non-negative ints, got {type(raw).__name__}")
    if len(raw) > MAX_NDIM:
        raise WireError(f"ndarray shape has {len(raw)} dimensions; at most {MAX_NDIM} are allowed")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in raw):
        raise WireError(f"ndarray shape must be a list of non-negative ints, got {short_repr(list(raw))}")
    return tuple(raw)


def _decode_ndarray(obj: dict) -> np.ndarray:
    missing = [k.decode() for k in (b"data", b"dtype", b"shape") if k not in obj]
    if missing:
        raise WireError(f"ndarray descriptor lacks {missing}; it needs data, dtype and shape")
    data = obj[b"data"]
    if not isinstance(data, bytes):
        raise WireError(f"ndarray data must be msgpack bin (bytes), got {type(data).__name__}")
    dtype = _parse_dtype(obj[b"dtype"])
    shape = _parse_shape(obj[b"shape"])
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise WireError(
            f"ndarray data has {len(data)} bytes but shape {cut(str(shape), 120)} of dtype {dtype.str} "
            f"needs {cut(str(expected), 40)}"
        )
    try:
        return np.ndarray(buffer=data, dtype=dtype, shape=shape)
    except (ValueError, OverflowError, TypeError) as err:  # e.g. an empty array with a dimension > 2**63
        raise WireError(
            f"ndarray shape {short_repr(shape, 200)} of dtype {dtype.str} is not representable "
            f"({cut(str(err), 120)})"
        ) from None


def _decode_npgeneric(obj: dict) -> np.generic:
    if b"data" not in obj or b"dtype" not in obj:
        raise WireError("numpy scalar descriptor needs data and dtype")
    dtype = _parse_dtype(obj[b"dtype"])
    try:
        return dtype.type(obj[b"data"])
    except (TypeError, ValueError, OverflowError) as err:
        raise WireError(
            f"numpy scalar {short_repr(obj[b'data'])} does not fit dtype {dtype.str} ({cut(str(err), 120)})"
        ) from None


def _object_hook(obj: dict) -> Any:
    if NDARRAY_KEY in obj:
        return _decode_ndarray(obj)
    if NPGENERIC_KEY in obj:
        return _decode_npgeneric(obj)
    return obj


def unpackb(data: bytes, limits: WireLimits | None = DEFAULT_LIMITS) -> Any:
    """Decode msgpack bytes written by `packb` or by openpi_client; raises `WireError` on bad input.

    `limits` are checked by `scan` before decoding and by msgpack while decoding (None: unchecked,
    for trusted data only)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    kwargs: dict[str, Any] = {}
    if limits is not None:
        scan(data, limits)
        kwargs = limits.msgpack_kwargs()
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=True, **kwargs)
    except WireError:
        raise
    except msgpack.ExtraData:
        raise WireError("message holds more than one msgpack object (trailing bytes)") from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as err:
        # msgpack signals truncated, malformed, too-deep and non-UTF-8 input with ValueError
        # subclasses (FormatError, StackError, UnicodeDecodeError); bad map keys with ValueError.
        detail = f": {cut(str(err), 200)}" if str(err) else ""
        raise WireError(f"malformed msgpack ({type(err).__name__}{detail})") from None
