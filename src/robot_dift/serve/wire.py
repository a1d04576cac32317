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
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

NDARRAY_KEY = b"__ndarray__"
NPGENERIC_KEY = b"__npgeneric__"
REFUSED_DTYPE_KINDS = ("O", "V", "c")  # object, void/structured, complex: as openpi_client refuses
MAX_NDIM = 32  # NumPy's own limit (NPY_MAXDIMS) in 1.x; larger shapes are refused as malformed


class WireError(ValueError):
    """A message that is not valid msgpack-numpy; the text names what is wrong."""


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


def _parse_dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str):
        raise WireError(f"ndarray dtype must be a string like '<f4', got {type(raw).__name__}")
    try:
        dtype = np.dtype(raw)
    except (TypeError, ValueError, SyntaxError) as err:
        raise WireError(f"ndarray dtype {raw!r} is not a NumPy dtype ({err})") from None
    if dtype.kind in REFUSED_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(
            f"ndarray dtype {raw!r} (kind {dtype.kind!r}) is refused: object, structured and complex"
        )
    return dtype


def _parse_shape(raw: Any) -> tuple[int, ...]:
    if not isinstance(raw, (list, tuple)):
        raise WireError(f"ndarray shape must be a list of non-negative ints, got {type(raw).__name__}")
    if len(raw) > MAX_NDIM:
        raise WireError(f"ndarray shape has {len(raw)} dimensions; at most {MAX_NDIM} are allowed")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in raw):
        raise WireError(f"ndarray shape must be a list of non-negative ints, got {list(raw)!r}")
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
            f"ndarray data has {len(data)} bytes but shape {shape} of dtype {dtype.str} needs {expected}"
        )
    try:
        return np.ndarray(buffer=data, dtype=dtype, shape=shape)
    except (ValueError, OverflowError, TypeError) as err:  # e.g. an empty array with a dimension > 2**63
        raise WireError(f"ndarray shape {shape} of dtype {dtype.str} is not representable ({err})") from None


def _decode_npgeneric(obj: dict) -> np.generic:
    if b"data" not in obj or b"dtype" not in obj:
        raise WireError("numpy scalar descriptor needs data and dtype")
    dtype = _parse_dtype(obj[b"dtype"])
    try:
        return dtype.type(obj[b"data"])
    except (TypeError, ValueError, OverflowError) as err:
        raise WireError(f"numpy scalar {obj[b'data']!r} does not fit dtype {dtype.str} ({err})") from None


def _object_hook(obj: dict) -> Any:
    if NDARRAY_KEY in obj:
        return _decode_ndarray(obj)
    if NPGENERIC_KEY in obj:
        return _decode_npgeneric(obj)
    return obj


def unpackb(data: bytes) -> Any:
    """Decode msgpack bytes written by `packb` or by openpi_client; raises `WireError` on bad input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=True)
    except WireError:
        raise
    except msgpack.ExtraData:
        raise WireError("message holds more than one msgpack object (trailing bytes)") from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as err:
        # msgpack signals truncated, malformed, too-deep and non-UTF-8 input with ValueError
        # subclasses (FormatError, StackError, UnicodeDecodeError); bad map keys with ValueError.
        detail = f": {err}" if str(err) else ""
        raise WireError(f"malformed msgpack ({type(err).__name__}{detail})") from None
