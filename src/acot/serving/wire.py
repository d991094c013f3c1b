"""The wire format: msgpack with numpy arrays, byte-compatible with openpi's `msgpack_numpy`.

An array travels as {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape} and a
numpy scalar as {b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}. Never pickle: object, void and
complex dtypes are refused in both directions.
"""

from __future__ import annotations

import msgpack
import numpy as np


class WireError(ValueError):
    """A frame that cannot be decoded; the message names the problem."""


def _encode(obj):
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in "VOc":
        raise WireError(f"dtype {obj.dtype} cannot be sent")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _decode(obj: dict):
    if b"__ndarray__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            if dtype.kind in "VOc":
                raise WireError(f"array dtype {dtype} is not accepted")
            shape = tuple(int(s) for s in obj[b"shape"])
            return np.frombuffer(obj[b"data"], dtype=dtype).reshape(shape).copy()  # writable, owns its memory
        except WireError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise WireError(f"malformed array: {exc}") from None
    if b"__npgeneric__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            if dtype.kind in "VOc":
                raise WireError(f"scalar dtype {dtype} is not accepted")
            return dtype.type(obj[b"data"])
        except WireError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise WireError(f"malformed numpy scalar: {exc}") from None
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes):
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except (msgpack.exceptions.ExtraData, msgpack.exceptions.FormatError, msgpack.exceptions.StackError,
            ValueError, TypeError) as exc:  # fmt: skip
        raise WireError(f"not a msgpack frame: {exc}") from None
