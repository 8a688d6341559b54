"""Violation records of a raw chunk against a contract's hard limits, and the exact compliance test.

Kinds (``KINDS``): ``bounds``, ``velocity``, ``acceleration``, ``jerk`` (a limit of the contract's hard
tier broken, with the carried predecessors of the chunk for the first steps), ``non_finite``,
``shape``, ``dtype`` (the chunk is unusable and is always held).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, overload

import numpy as np

from safecontract.proxy.enforcement.numpy_kernels import Limits

__all__ = ["KINDS", "KIND_ORDER", "Violation", "ViolationTable", "detect_violations", "make_violation", "quick_ok"]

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


class ViolationTable(Sequence[Violation]):
    """Violation records as columns: one (n,) array per field, in record order.

    What the guard keeps and passes around (no per-record Python objects on the hot path). It is a
    read-only ``Sequence[Violation]``: ``len``, iteration, ``t[i]`` (a :class:`Violation`, built on
    demand), ``t[a:b]`` (a table), and ``==`` against any sequence of records (a list included).
    Records become dicts only at the edges (:meth:`to_dicts`: the same dicts as ``Violation.to_dict``).
    Columns are int64 (step, chunk, index, joint, kind: codes into ``KINDS``) or float64 (value, limit,
    magnitude).
    """

    __slots__ = ("_block", "_counts", "_n", "chunk", "index", "joint", "kind", "limit", "magnitude", "step", "value")

    def __init__(self, step: np.ndarray, chunk: np.ndarray, index: np.ndarray, joint: np.ndarray,
                 kind: np.ndarray, value: np.ndarray, limit: np.ndarray, magnitude: np.ndarray, *,
                 counts: dict[str, int] | None = None) -> None:
        """(n,) columns; ``counts``: ``counts()`` when the producer already knows it."""
        self.step, self.chunk, self.index, self.joint = step, chunk, index, joint
        self.kind, self.value, self.limit, self.magnitude = kind, value, limit, magnitude
        self._counts = counts
        self._n = len(index)
        self._block = None

    @classmethod
    def from_block(cls, block: np.ndarray, counts: dict[str, int] | None = None) -> ViolationTable:
        """A table over one (n, 8) int64 block, a row per record, columns in ``_FIELDS`` order, the last
        three holding the float64 fields' bits (what the compiled kernel writes). The block is owned by the table; the
        column attributes are views of it, made on first access (the hot path reads none of them)."""
        t = object.__new__(cls)
        t._block, t._counts, t._n = block, counts, int(block.shape[0])
        return t

    def __getattr__(self, name: str) -> np.ndarray:
        # Reached only for an unset slot: the columns of a table made by from_block, not yet viewed.
        block = object.__getattribute__(self, "_block") if name in _FIELD_SET else None
        if block is None:
            raise AttributeError(name)
        self.step, self.chunk, self.index, self.joint, self.kind = block[:, :5].T
        self.value, self.limit, self.magnitude = block.view(np.float64)[:, 5:].T
        return object.__getattribute__(self, name)

    @classmethod
    def empty(cls) -> ViolationTable:
        return _EMPTY

    @classmethod
    def of(cls, step_start: int, chunk: int, index: np.ndarray, joint: np.ndarray, kind: np.ndarray,
           value: np.ndarray, limit: np.ndarray, magnitude: np.ndarray) -> ViolationTable:
        """Records of one chunk: ``step = step_start + index``; (n,) int / float columns."""
        index = np.asarray(index, dtype=np.int64)
        return cls(index + step_start, np.full(index.size, chunk, dtype=np.int64), index,
                   np.asarray(joint, dtype=np.int64), np.asarray(kind, dtype=np.int64),
                   np.asarray(value, dtype=np.float64), np.asarray(limit, dtype=np.float64),
                   np.asarray(magnitude, dtype=np.float64))

    @classmethod
    def from_records(cls, records: Iterable[Violation]) -> ViolationTable:
        recs = list(records)
        if not recs:
            return _EMPTY
        cols = list(zip(*((v.step, v.chunk, v.index, v.joint, KIND_ORDER[v.kind], v.value, v.limit, v.magnitude)
                          for v in recs), strict=True))
        ints = [np.asarray(c, dtype=np.int64) for c in cols[:4]]
        return cls(*ints, np.asarray(cols[4], dtype=np.int64), *(np.asarray(c, dtype=np.float64) for c in cols[5:]))

    def __len__(self) -> int:
        return self._n

    @overload
    def __getitem__(self, i: int) -> Violation: ...
    @overload
    def __getitem__(self, i: slice) -> ViolationTable: ...
    def __getitem__(self, i: int | slice) -> Violation | ViolationTable:
        if isinstance(i, slice):
            return ViolationTable(*(getattr(self, f)[i] for f in _FIELDS))
        n = len(self)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError("violation index out of range")
        return make_violation(int(self.step[j]), int(self.chunk[j]), int(self.index[j]), int(self.joint[j]),
                              KINDS[int(self.kind[j])], float(self.value[j]), float(self.limit[j]),
                              float(self.magnitude[j]))

    def __iter__(self) -> Iterator[Violation]:
        cols = [getattr(self, f).tolist() for f in _FIELDS]
        for s, c, i, j, k, v, li, m in zip(*cols, strict=True):
            yield make_violation(s, c, i, j, KINDS[k], v, li, m)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, ViolationTable):
            return len(self) == len(other) and all(
                np.array_equal(getattr(self, f), getattr(other, f), equal_nan=f in _FLOAT_FIELDS) for f in _FIELDS)
        if isinstance(other, Sequence) and not isinstance(other, (str, bytes)):
            return len(self) == len(other) and list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"ViolationTable({list(self)!r})"

    @property
    def kinds(self) -> list[str]:
        """The kind name of every record."""
        return [KINDS[k] for k in self.kind.tolist()]

    def head(self, n: int) -> ViolationTable:
        """The first ``n`` records (all when there are fewer)."""
        if n >= len(self):
            return self
        block = self._block  # a table over a block: a view of its first rows (blocks are never written)
        return self[:n] if block is None else ViolationTable.from_block(block[:n])

    def counts(self) -> dict[str, int]:
        """Records per kind name (kinds with none left out), in ``KINDS`` order."""
        if self._counts is not None:
            return dict(self._counts)
        if not len(self):
            return {}
        c = np.bincount(self.kind, minlength=len(KINDS)).tolist()
        return {KINDS[i]: n for i, n in enumerate(c) if n}

    def to_dicts(self, limit: int | None = None) -> list[dict[str, Any]]:
        """The first ``limit`` records (all for None) as ``Violation.to_dict`` dicts."""
        n = self._n if limit is None else max(0, min(int(limit), self._n))
        if not n:
            return []
        block = self._block
        if block is None:
            cols = [getattr(self, f)[:n].tolist() for f in _FIELDS]
        else:  # a row per record: two conversions instead of eight
            rows = block[:n]
            cols = rows[:, :5].T.tolist() + rows.view(np.float64)[:, 5:].T.tolist()
        if math.isfinite(sum(cols[5]) + sum(cols[6]) + sum(cols[7])):
            # A finite sum means every value, limit and magnitude is finite (one NaN or infinity makes the
            # sum NaN or infinite; an overflow of finite values only sends us down the checking path).
            return [{"step": s, "chunk": c, "index": i, "joint": j, "kind": KINDS[k], "value": v, "limit": li,
                     "magnitude": m} for s, c, i, j, k, v, li, m in zip(*cols, strict=True)]
        return [{"step": s, "chunk": c, "index": i, "joint": j, "kind": KINDS[k], "value": _json_float(v),
                 "limit": _json_float(li), "magnitude": _json_float(m)}
                for s, c, i, j, k, v, li, m in zip(*cols, strict=True)]


_FIELDS = ("step", "chunk", "index", "joint", "kind", "value", "limit", "magnitude")
_FIELD_SET = frozenset(_FIELDS)
_FLOAT_FIELDS = frozenset({"value", "limit", "magnitude"})
_I0, _F0 = np.zeros(0, dtype=np.int64), np.zeros(0)
_EMPTY = ViolationTable(_I0, _I0, _I0, _I0, _I0, _F0, _F0, _F0)
for _a in (_I0, _F0):
    _a.setflags(write=False)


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
                      chunk_index: int, step_start: int) -> ViolationTable:
    """All violations of the raw chunk against the TRUE contract (with carried predecessors),
    sorted by (index, joint, kind). The numpy reference of the compiled kernel (enforcement/numba_kernels.py)."""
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
        return _EMPTY
    t_a = np.concatenate([p[0] for p in parts])
    j_a = np.concatenate([p[1] for p in parts])
    k_a = np.concatenate([np.full(p[0].size, p[2]) for p in parts])
    order_idx = np.lexsort((k_a, j_a, t_a))
    return ViolationTable.of(step_start, chunk_index, t_a[order_idx], j_a[order_idx], k_a[order_idx],
                             *(np.concatenate([p[i] for p in parts])[order_idx] for i in (3, 4, 5)))
