"""The json-numpy wire format of OpenVLA's ``deploy.py`` (``json_numpy.patch()``), bounded.

An array is the JSON object ``{"__numpy__": base64 of its C-order bytes, "dtype": numpy descr
string, "shape": [..]}`` (shape ``[]``: a scalar). ``loads_action`` decodes an upstream answer
(one action array, a map holding ``"actions"``/``"action"``, or either as a JSON string: deploy.py's
"double-encoded" form) with limits on size and dtype;
``dumps_array`` encodes an array exactly as json-numpy does, so a json-numpy client reads it.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

import numpy as np

from safecontract.wire.limits import DecodeError, is_supported_dtype


def _hook(dct: dict[str, Any]) -> Any:
    if "__numpy__" not in dct:
        return dct
    descr, shape = dct.get("dtype"), dct.get("shape")
    if not isinstance(descr, str) or not isinstance(shape, list) or len(shape) > 8 \
            or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise DecodeError("json-numpy array with an invalid dtype or shape")
    try:
        dtype = np.dtype(descr)
    except TypeError:
        raise DecodeError(f"json-numpy array with an unknown dtype {descr!r}") from None
    if not is_supported_dtype(dtype, allow_strings=False):
        raise DecodeError(f"json-numpy array with an unsupported dtype {descr!r}")
    try:
        raw = base64.b64decode(dct["__numpy__"], validate=True)
    except (binascii.Error, TypeError, ValueError):
        raise DecodeError("json-numpy array with invalid base64") from None
    count = int(np.prod(shape)) if shape else 1
    if len(raw) != count * dtype.itemsize:
        raise DecodeError("json-numpy array whose bytes do not match its shape")
    arr = np.frombuffer(raw, dtype=dtype)
    return arr.reshape(shape) if shape else arr[0]


def loads_action(body: bytes, *, max_bytes: int) -> np.ndarray:
    """The action array of an OpenVLA-style answer: a json-numpy array, or a map with ``actions`` /
    ``action``. Raises DecodeError (over ``max_bytes``, not JSON, no numeric array)."""
    if len(body) > max_bytes:
        raise DecodeError(f"frame too large: {len(body)} bytes > {max_bytes}")
    try:
        value = json.loads(body, object_hook=_hook)
    except (ValueError, RecursionError) as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError("not JSON") from None
    if isinstance(value, str) and value.lstrip().startswith("{"):  # deploy.py's "double-encoded" answer
        return loads_action(value.encode(), max_bytes=max_bytes)
    if isinstance(value, dict):
        value = value.get("actions", value.get("action"))
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        raise DecodeError("no numeric action array")
    return value


def dumps_array(arr: np.ndarray) -> bytes:
    """``json_numpy.dumps(arr)`` (C-order bytes, numpy descr, shape), as UTF-8 bytes."""
    arr = np.ascontiguousarray(arr)
    descr = np.lib.format.dtype_to_descr(arr.dtype)
    return json.dumps({"__numpy__": base64.b64encode(arr.tobytes()).decode(), "dtype": descr,
                       "shape": list(arr.shape)}).encode()
