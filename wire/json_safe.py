"""The one converter from numpy-bearing values to JSON-safe builtins (numpy only).

Every report, record and REST answer passes through `json_safe` so that NaN, numpy scalars, arrays,
bytes and paths are treated the same everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

import numpy as np

__all__ = ["json_safe"]


def json_safe(obj: Any, *, max_array: int | None = None, keep_nonfinite: bool = False) -> Any:
    """Builtins only: ndarray -> nested lists, numpy scalars -> Python, tuples -> lists, keys -> str.

    - NaN/Inf become None (strict JSON refuses them) unless `keep_nonfinite` (msgpack carries them);
    - an array with more than `max_array` elements (or a non-numeric dtype when `max_array` is set)
      becomes `{"ndarray": {"shape", "dtype"}}` instead of its contents;
    - bytes become `{"bytes": length}`; paths become str; any other object its `str()`.
    """
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return obj if keep_nonfinite or math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {_key(k): json_safe(v, max_array=max_array, keep_nonfinite=keep_nonfinite) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v, max_array=max_array, keep_nonfinite=keep_nonfinite) for v in obj]
    if isinstance(obj, np.ndarray):
        if max_array is not None and (obj.dtype.kind not in "biuf" or obj.size > max_array):
            return {"ndarray": {"shape": list(obj.shape), "dtype": obj.dtype.str}}
        return json_safe(obj.tolist(), max_array=max_array, keep_nonfinite=keep_nonfinite)
    if isinstance(obj, np.generic):
        return json_safe(obj.item(), max_array=max_array, keep_nonfinite=keep_nonfinite)
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return {"bytes": len(obj)}
    if isinstance(obj, PurePath):
        return str(obj)
    return str(obj)


def _key(k: Any) -> str:
    return k.decode("utf-8", "replace") if isinstance(k, bytes) else str(k)
