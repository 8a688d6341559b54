"""What the guard accepts: chunks as arrays, the validity of a raw chunk, the monitor-only contract."""

from __future__ import annotations

from typing import Any

import numpy as np

from safecontract.proxy.contract.model import Contract

__all__ = ["as_array", "is_valid_raw", "unbounded_contract"]


def is_valid_raw(arr: np.ndarray | None, dim: int | None) -> bool:
    """A usable raw chunk: a finite, real-numeric (H >= 1, dim) array."""
    return (
        arr is not None and arr.ndim == 2 and arr.shape[0] >= 1 and arr.shape[1] == dim
        and arr.dtype.kind in "iuf" and bool(np.isfinite(arr).all())
    )


def as_array(chunk: Any) -> np.ndarray | None:
    """The chunk as an ndarray, or None when it cannot even be viewed as one (ragged lists etc.)."""
    if isinstance(chunk, np.ndarray):
        return chunk
    try:
        return np.asarray(chunk)
    except (ValueError, TypeError):
        return None


def unbounded_contract(dim: int) -> Contract:
    """The contract of a monitor-only guard: no bounds, no velocity limit (validity checks only).

    Contract bounds must be finite, so "no bound" is ±1e30: far beyond any actuator, representable
    in float32 (so float32 chunks keep their dtype), and with room for the enforcer's tolerances.
    """
    big = np.full(dim, 1e30)
    return Contract(lower=-big, upper=big, max_delta=np.full(dim, np.inf), name="none",
                    metadata={"monitor_only": True})
