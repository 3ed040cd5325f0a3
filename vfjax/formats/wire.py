"""The live critic's wire protocol: msgpack-numpy messages (docs/serving.md).

The format policy servers such as openpi's use: every message is a msgpack map; numpy arrays
travel as `{"__ndarray__": True, "data": <bytes>, "dtype": <dtype.str>, "shape": [...]}`, numpy
scalars as `{"__npgeneric__": True, "data": <value>, "dtype": <dtype.str>}`. The server
(`features.serve`) and the client (`vfjax.client`) both pack and unpack through here.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

# Array dtypes allowed on the wire: booleans, integers, floats. Object, void and complex arrays
# are refused on unpacking (an object array built from raw bytes would hold wild pointers).
WIRE_KINDS = "biuf"


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in WIRE_KINDS:
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        return {
            "__ndarray__": True,
            "data": np.ascontiguousarray(obj).tobytes(),
            "dtype": obj.dtype.str,
            "shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in WIRE_KINDS:
            raise TypeError(f"cannot send a scalar of dtype {obj.dtype}")
        return {"__npgeneric__": True, "data": obj.item(), "dtype": obj.dtype.str}
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def _unpack_hook(obj: dict) -> Any:
    if obj.get("__ndarray__") is True:
        dtype = np.dtype(obj["dtype"])
        if dtype.kind not in WIRE_KINDS:
            raise ValueError(f"array dtype {dtype} is not allowed on the wire")
        shape = tuple(int(n) for n in obj["shape"])
        data = obj["data"]
        if not isinstance(data, bytes):
            raise ValueError("array data must be bytes")
        need = math.prod(shape) * dtype.itemsize
        if any(n < 0 for n in shape) or need != len(data):
            raise ValueError(
                f"array of shape {list(shape)} and dtype {dtype} needs {need} bytes, "
                f"the message has {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if obj.get("__npgeneric__") is True:
        dtype = np.dtype(obj["dtype"])
        if dtype.kind not in WIRE_KINDS:
            raise ValueError(f"scalar dtype {dtype} is not allowed on the wire")
        return dtype.type(obj["data"])
    return obj


def pack(obj: Any) -> bytes:
    """A message (dicts, lists, numbers, strings, numpy arrays) as msgpack-numpy bytes."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """The inverse of `pack`; arrays come back read-only, viewing the message's bytes."""
    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=False)
