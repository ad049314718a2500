"""The wire format of `limode serve`: msgpack frames, numpy arrays as openpi packs them.

An array travels as the map {"__ndarray__": true, "data": raw bytes, "dtype": dtype.str,
"shape": [...]}, which is what openpi's `msgpack_numpy` module writes and reads (not the PyPI
`msgpack-numpy` layout), so a client written for an openpi server can talk to this one.
"""
from __future__ import annotations

import functools

import msgpack
import numpy as np


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "VOc":
            raise ValueError(f"cannot send arrays of dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


class WireError(ValueError):
    """A frame that is not a valid message (bad msgpack, a malformed array)."""


def _decode(obj: dict):
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        get = lambda k: obj[k.encode()] if k.encode() in obj else obj[k]  # noqa: E731
        try:
            dtype = np.dtype(get("dtype"))
            shape = tuple(int(s) for s in get("shape"))
            data = get("data")
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"malformed array: {e}") from None
        if dtype.kind in "VOc" or not isinstance(data, (bytes, bytearray)):
            raise WireError(f"malformed array: dtype {dtype}, data of type {type(data).__name__}")
        if int(np.prod(shape)) * dtype.itemsize != len(data):
            raise WireError(f"malformed array: shape {list(shape)} of {dtype} needs "
                            f"{int(np.prod(shape)) * dtype.itemsize} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    return obj


packb = functools.partial(msgpack.packb, default=_encode, use_bin_type=True)


def unpackb(data: bytes):
    """Decode one frame; WireError on anything that is not a well-formed message."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several error types on garbage
        raise WireError(f"not a msgpack frame ({type(e).__name__})") from None
