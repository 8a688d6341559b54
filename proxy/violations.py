"""Violation records of a raw chunk against a contract's hard limits, and the exact compliance test.

Kinds (``KINDS``): ``bounds``, ``velocity``, ``acceleration``, ``jerk`` (a limit of the contract's hard
tier broken, with the carried predecessors of the chunk for the first steps), ``non_finite``,
``shape``, ``dtype`` (the chunk is unusable and is always held).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from safecontract.proxy.enforce_kernels import Limits

__all__ = ["KINDS", "KIND_ORDER", "Violation", "detect_violations", "make_violation", "quick_ok"]

KINDS = ("bounds", "velocity", "acceleration", "jerk", "non_finite", "shape", "dtype")
KIND_ORDER = {k: i for i, k in enumerate(KINDS)}


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class Violation:
    """One broken limit of the RAW chunk.

    ``step`` is the global step (``step_start + index``), ``chunk`` the chunk index, ``index`` the step
    within the chunk, ``joint`` the joint (-1 when the whole chunk is affected: shape/dtype).
    ``value``: bounds → the action; velocity/acceleration/jerk → the signed 1st/2nd/3rd difference;
    non_finite → the value (NaN/±Inf); shape → the offending size; dtype → NaN.
    ``limit``: the violated bound side / rate limit (NaN for non_finite/dtype).
    ``magnitude`` >= 0: how far past the limit (``inf`` for non_finite/dtype).
    """

    step: int
    chunk: int
    index: int
    joint: int
    kind: str
    value: float
    limit: float
    magnitude: float

    def to_dict(self) -> dict:
        """JSON-safe dict; non-finite floats (NaN, ±Inf) become ``None`` (strict JSON has neither)."""
        return {
            "step": self.step,
            "chunk": self.chunk,
            "index": self.index,
            "joint": self.joint,
            "kind": self.kind,
            "value": _json_float(self.value),
            "limit": _json_float(self.limit),
            "magnitude": _json_float(self.magnitude),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Violation:
        """Inverse of :meth:`to_dict` (``None`` floats come back as NaN; ±Inf are not recovered)."""
        kind = d["kind"]
        if kind not in KIND_ORDER:
            raise ValueError(f"unknown violation kind {kind!r}; expected one of {KINDS}")

        def f(key: str) -> float:
            v = d.get(key)
            return math.nan if v is None else float(v)

        return cls(int(d["step"]), int(d["chunk"]), int(d["index"]), int(d["joint"]), kind,
                   f("value"), f("limit"), f("magnitude"))


def make_violation(step: int, chunk: int, index: int, joint: int, kind: str, value: float, limit: float,
               magnitude: float) -> Violation:
    # Frozen-dataclass __init__ costs ~1 us (object.__setattr__ per field); a noisy chunk can carry
    # hundreds of records, so fill the instance dict directly. Same object, same fields.
    v = object.__new__(Violation)
    v.__dict__.update(step=step, chunk=chunk, index=index, joint=joint, kind=kind, value=value, limit=limit,
                      magnitude=magnitude)
    return v


def quick_ok(raw: np.ndarray, hist: np.ndarray, lim: Limits, max_jerk: np.ndarray | None,
             scratch: list[np.ndarray]) -> bool:
    """True iff the raw chunk breaks no limit; exact, and NaN/Inf make it False.

    Uses ``min(x - lo) >= 0`` rather than per-joint reductions (2-3x faster for small chunks):
    IEEE subtraction is sign-exact (x - y == 0 iff x == y, gradual underflow), so this is the same
    test as ``x >= lo``; NaN propagates through ``min`` and fails the comparison.
    """
    if not ((raw - lim.lo).min() >= 0.0 and (lim.hi - raw).min() >= 0.0):
        return False
    k = hist.shape[0]
    H = raw.shape[0]
    if k + H < 2:
        return True  # a single action with no predecessor: nothing to difference
    ext = scratch[0]  # reused: allocating a buffer per chunk costs more than the test itself
    if ext.shape[0] < k + H:
        ext = scratch[0] = np.empty((k + H + 8, raw.shape[1]))
    ext[:k] = hist
    ext[k:k + H] = raw
    ext = ext[:k + H]
    d1 = ext[1:] - ext[:-1]
    if lim.v_finite and not (lim.v - np.abs(d1)).min() >= 0.0:
        return False
    a, jk = lim.a, max_jerk
    if len(d1) < 2 or (a is None and jk is None):
        return True
    d2 = d1[1:] - d1[:-1]
    if a is not None and not (a - np.abs(d2)).min() >= 0.0:
        return False
    return jk is None or len(d2) < 2 or bool((jk - np.abs(d2[1:] - d2[:-1])).min() >= 0.0)

def detect_violations(raw: np.ndarray, hist: np.ndarray, lim: Limits, max_jerk: np.ndarray | None,
                      chunk_index: int, step_start: int) -> list[Violation]:
    """All violations of the raw chunk against the TRUE contract (with carried predecessors),
    sorted by (index, joint, kind)."""
    lo, hi = lim.lo, lim.hi
    k = hist.shape[0]
    ext = np.concatenate([hist, raw]) if k else raw
    parts: list[tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray, np.ndarray]] = []
    for mask, side in ((raw < lo, lo), (raw > hi, hi)):
        t_i, j_i = np.nonzero(mask)
        if t_i.size:
            vals = raw[t_i, j_i]
            lims = side[j_i]
            parts.append((t_i, j_i, 0, vals, lims, np.abs(vals - lims)))
    diffs = ext
    for order, limit in ((1, lim.v), (2, lim.a), (3, max_jerk)):
        if len(diffs) < 2:
            break
        diffs = diffs[1:] - diffs[:-1]
        if limit is None:
            continue
        # Row r of the order-n difference of ext belongs to ext index r+n, i.e. chunk step r+n-k.
        first = max(0, k - order)
        r_i, j_i = np.nonzero(np.abs(diffs[first:]) > limit)
        if r_i.size:
            r_i = r_i + first
            vals = diffs[r_i, j_i]
            lims = limit[j_i]
            parts.append((r_i + (order - k), j_i, order, vals, lims, np.abs(vals) - lims))
    if not parts:
        return []
    t_a = np.concatenate([p[0] for p in parts])
    j_a = np.concatenate([p[1] for p in parts])
    k_a = np.concatenate([np.full(p[0].size, p[2]) for p in parts])
    order_idx = np.lexsort((k_a, j_a, t_a))
    cols = [t_a[order_idx].tolist(), j_a[order_idx].tolist(), k_a[order_idx].tolist()]
    cols += [np.concatenate([p[i] for p in parts])[order_idx].tolist() for i in (3, 4, 5)]
    return [make_violation(step_start + t, chunk_index, t, j, KINDS[kc], val, li, mg)
            for t, j, kc, val, li, mg in zip(*cols, strict=True)]
