"""The wire format: msgpack with numpy arrays, byte-compatible with openpi's `msgpack_numpy`.

An array travels as {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape} and a
numpy scalar as {b"__npgeneric__": True, b"data": value, b"dtype": dtype.str} (string keys are read too, as
other msgpack encoders write them). Never pickle: object, void and complex dtypes are refused in both directions.
Decoding never raises anything but `WireError`: whatever a frame holds, the server can answer it.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

REFUSED_KINDS = "VOc"  # void (structured), object (pickle), complex


class WireError(ValueError):
    """A frame that cannot be decoded; the message names the problem."""


def _encode(obj):
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in REFUSED_KINDS:
        raise WireError(f"dtype {obj.dtype} cannot be sent")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _dtype(value, what: str) -> np.dtype:
    if not isinstance(value, str | bytes):  # np.dtype(None) would quietly mean float64
        raise WireError(f"{what} dtype must be a dtype string such as '<f4', got {type(value).__name__}")
    try:
        dtype = np.dtype(value)
    except Exception:  # noqa: BLE001 - numpy raises TypeError, ValueError or SyntaxError for odd strings
        raise WireError(f"{what} dtype {value!r} is not a numpy dtype") from None
    if dtype.kind in REFUSED_KINDS:
        raise WireError(f"{what} dtype {dtype} is not accepted")
    return dtype


def _array(obj: dict) -> np.ndarray:
    dtype = _dtype(obj.get("dtype"), "array")
    shape, data = obj.get("shape"), obj.get("data")
    if not isinstance(shape, list | tuple) or not all(type(s) is int and s >= 0 for s in shape):
        raise WireError(f"malformed array: shape must be a list of non-negative integers, got {shape!r:.80}")
    if not isinstance(data, bytes):
        raise WireError(f"malformed array: data must be bytes, got {type(data).__name__}")
    if dtype.itemsize == 0:
        raise WireError(f"array dtype {dtype} has no size")
    need = math.prod(shape) * dtype.itemsize  # Python ints: no overflow, however large the shape
    if need != len(data):
        raise WireError(f"malformed array: shape {list(shape)} of {dtype} needs {need} bytes, data holds {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # writable, owns its memory


def _scalar(obj: dict) -> np.generic:
    dtype, value = _dtype(obj.get("dtype"), "scalar"), obj.get("data")
    if not isinstance(value, bool | int | float | str | bytes):
        raise WireError(f"malformed numpy scalar: data must be a number, string or bytes, got {type(value).__name__}")
    try:
        with np.errstate(over="raise", invalid="raise"):  # 1e10 as float16 is an error, not inf
            out = dtype.type(value)
    except Exception:  # noqa: BLE001 - OverflowError, FloatingPointError, ValueError, TypeError
        raise WireError(f"numpy scalar {value!r:.40} does not fit dtype {dtype}") from None
    if not isinstance(out, np.generic):
        raise WireError(f"numpy scalar of dtype {dtype} decoded to {type(out).__name__}")
    return out


_MARKERS = frozenset({"__ndarray__", "__npgeneric__", b"__ndarray__", b"__npgeneric__"})


def _decode(pairs: list[tuple]):
    obj = dict(pairs)
    if len(obj) != len(pairs):  # msgpack itself lets the last of two equal keys win
        seen = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise WireError(f"a map holds the key {dup!r:.60} twice")
    if _MARKERS.isdisjoint(obj):  # an ordinary map: every map of every request passes here
        return obj
    fields = {k.decode("latin-1") if isinstance(k, bytes) else k: v for k, v in obj.items()}
    return _array(fields) if "__ndarray__" in fields else _scalar(fields)


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes):
    try:
        return msgpack.unpackb(data, object_pairs_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 - msgpack's errors, bad UTF-8, unhashable keys, ...: all a bad frame
        raise WireError(f"not a msgpack frame: {type(exc).__name__}: {exc}") from None
