"""Wire format: msgpack with numpy arrays as ``{"__nd__": True, "dtype", "shape", "data"}`` (no pickle).

Used by both the server and the robot client; depends on numpy and msgpack only.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_ALLOWED_KINDS = set("biuf")  # bool, signed, unsigned, float: nothing that could carry objects


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ALLOWED_KINDS:
            raise TypeError(f"cannot send arrays of dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {"__nd__": True, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialize {type(obj).__name__}")


def _hook(obj: dict) -> Any:
    if obj.get("__nd__") is True:
        dtype = np.dtype(obj["dtype"])
        if dtype.kind not in _ALLOWED_KINDS:
            raise ValueError(f"refusing array of dtype {dtype}")
        return np.frombuffer(obj["data"], dtype=dtype).reshape(obj["shape"]).copy()
    return obj


def pack(message: Any) -> bytes:
    return msgpack.packb(message, default=_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=False)


TOKEN_ENV = "DSPV2_TOKEN"  # the shared token, for both ``dspv2 serve`` and the client
