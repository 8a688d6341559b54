"""Enforcement of a :class:`~safecontract.proxy.contract.Contract` over action chunks.

An :class:`Enforcer` receives chunks ``(H, D)`` (H steps, D joints, env units) one after another and
carries state between them: the last executed actions (at most three, for velocity/acceleration/jerk
checks across chunk boundaries). With ``executed_steps = K`` the robot executes only the first K steps
of each chunk, so the carried predecessor of the next chunk is the enforced action at index ``K-1``.

Modes (``MODES``):

``monitor``
    Never changes a valid chunk (bit-identical copy); only records violations.
``clip``
    The paper's rule, applied step by step: clip to bounds, clamp each joint's delta against the
    **enforced** predecessor to ``±max_delta``, re-clip (the re-clip only matters when the predecessor
    itself is out of bounds, e.g. after :meth:`Enforcer.reset` with an out-of-bounds robot state).
``scale``
    Clip the target to bounds, then shrink the whole delta vector by one factor
    ``min(1, min_j max_delta_j / |δ_j|)`` so the direction of motion is kept (MoveIt Servo style).
    With an acceleration limit the factor is also limited to keep every joint within it; when no
    common factor can (a joint must keep moving while another must stop) the step falls back to the
    per-joint clamp of clip mode and the direction is not kept.
``reject``
    Any violation (of any kind) replaces the whole chunk by a hold at the last safe action.

Validity: NaN/±Inf anywhere, a shape other than ``(H, contract.dim)`` with ``H >= 1``, or a dtype that
is not real-numeric (bool, complex, object, str, datetime, ...) is never passed on, in any mode: the
chunk is replaced by a hold and recorded (kind ``non_finite`` / ``shape`` / ``dtype``).

Holds repeat :attr:`Enforcer.last_action`. When there is no predecessor yet (first chunk of a
session, no :meth:`Enforcer.reset` with a robot state) the hold target is the first all-finite row of
the chunk clipped to bounds, or, if there is none (or the chunk's shape/dtype is unusable), the
contract's midpoint. A hold is a stop: it always satisfies bounds and velocity, but stopping a moving
arm can itself exceed an acceleration/jerk limit; holds are exempt from those two.

Acceleration limits (``max_accel``) are detected in every mode and enforced in clip/scale: each
joint's delta is also kept within ``[u - A, u + A]`` (u = previous delta) and within the *braking
envelope*: the largest delta from which the joint can still stop before its bound while decelerating
by at most A per step. With that look-ahead the clamp never paints itself into a corner: from a state
it produced, a delta satisfying bounds, velocity and acceleration always exists (proof sketch: braking
by A per step from a state inside the envelope stays inside it). A chunk with no violation at all is
returned untouched (idempotency) even if it ends fast and close to a bound; if the next chunk then
cannot brake in time, bounds and velocity (hard) win over acceleration (best effort: the joint brakes
as hard as A allows) and the raw record shows the acceleration violation. In a chunk that has a
violation, compliant steps that leave the braking envelope are corrected too (braking starts early).

Jerk limits (``max_jerk``) are **detected only**. Enforcing them soundly together with position
bounds and acceleration limits needs a look-ahead over a third-order braking profile (a viability
kernel for a triple integrator, with acceleration ramps of unbounded length); a greedy per-step clamp
can leave no jerk-limited continuation that still keeps the bounds, and then it must break one
anyway. We prefer an honest violation record over a guarantee we cannot keep.

Exactness: outputs are checked with plain floating-point comparisons (``|a_t - a_{t-1}| <= max_delta``
in float64 of the returned values). Enforcement internally uses limits tightened by a few ulps of the
output dtype (bounds rounded inward to values representable in it) so that rounding of the result —
including the cast to a float32/float16 output — can never push an enforced action past the real limit.
Steps that comply with the real limits (against their enforced predecessor) are kept bit-exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from safecontract.proxy.contract import Contract

__all__ = ["MODES", "KINDS", "Violation", "EnforceResult", "Enforcer"]

from safecontract.proxy.modes import MODES, check_mode  # noqa: E402  (the one home of the mode names)
KINDS = ("bounds", "velocity", "acceleration", "jerk", "non_finite", "shape", "dtype")
_KIND_ORDER = {k: i for i, k in enumerate(KINDS)}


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
        if kind not in _KIND_ORDER:
            raise ValueError(f"unknown violation kind {kind!r}; expected one of {KINDS}")

        def f(key: str) -> float:
            v = d.get(key)
            return math.nan if v is None else float(v)

        return cls(int(d["step"]), int(d["chunk"]), int(d["index"]), int(d["joint"]), kind,
                   f("value"), f("limit"), f("magnitude"))


def _violation(step: int, chunk: int, index: int, joint: int, kind: str, value: float, limit: float,
               magnitude: float) -> Violation:
    # Frozen-dataclass __init__ costs ~1 us (object.__setattr__ per field); a noisy chunk can carry
    # hundreds of records, so fill the instance dict directly. Same object, same fields.
    v = object.__new__(Violation)
    v.__dict__.update(step=step, chunk=chunk, index=index, joint=joint, kind=kind, value=value, limit=limit,
                      magnitude=magnitude)
    return v


@dataclass
class EnforceResult:
    """Outcome of :meth:`Enforcer.enforce` for one chunk.

    ``actions``: (H, D) enforced chunk; dtype = the input's float dtype (float64 for integer input,
    and for the pathological case of a contract with a pinned joint not representable in that dtype).
    ``violations``: of the RAW chunk (all H steps, executed or not) against the contract, with the
    carried predecessors for the first steps; sorted by (index, joint, kind).
    ``modified``: (H,) bool, step changed by enforcement. ``held``: the chunk was replaced by a hold.
    """

    actions: np.ndarray
    violations: list[Violation]
    modified: np.ndarray
    held: bool
    hold_reason: str | None = None


class _Limits:
    """Contract limits as used internally for one output dtype (see module docstring, Exactness).

    ``lo/hi/v/a``: the true limits; ``*_l``: internal ones. Bounds are rounded inward to the output
    dtype; rate limits are tightened by a few ulps of the largest |bound| of the joint (an upper bound
    on any |action| the enforcer computes). So a joint whose |bound| / max_delta exceeds ~1e14
    (float64) or ~1e5 (float32) has no room for rounding and its computed steps become holds (delta
    0): such a limit is not representable at that magnitude anyway.
    """

    __slots__ = ("lo", "hi", "v", "a", "lo_l", "hi_l", "v_l", "a_l", "out_dtype", "v_finite", "out_type")

    def __init__(self, contract: Contract, dtype: np.dtype) -> None:
        lo, hi = contract.lower, contract.upper
        out = np.dtype(dtype)
        if out != np.float64:
            # Round the bounds inward to values representable in the output dtype, so that a cast
            # of any value in [lo_r, hi_r] stays in [lo_r, hi_r] (rounding is monotone).
            lo_c = lo.astype(out)
            lo_c = np.where(lo_c.astype(np.float64) < lo, np.nextafter(lo_c, out.type(np.inf)), lo_c)
            hi_c = hi.astype(out)
            hi_c = np.where(hi_c.astype(np.float64) > hi, np.nextafter(hi_c, out.type(-np.inf)), hi_c)
            lo_r, hi_r = lo_c.astype(np.float64), hi_c.astype(np.float64)
            if (lo_r > hi_r).any() or not np.isfinite(lo_r).all() or not np.isfinite(hi_r).all():
                out = np.dtype(np.float64)  # a bound not representable in this dtype: stay exact in float64
                lo_r, hi_r = lo, hi
        else:
            lo_r, hi_r = lo, hi
        scale = np.maximum(np.abs(lo_r), np.abs(hi_r))
        unit = np.spacing(scale) + np.spacing(scale.astype(out)).astype(np.float64)
        v = contract.max_delta
        # Rounding of p + δ, of the cast, and of the re-computed differences each cost < 1 unit;
        # the margins (4 units for Δ, 16 for Δ²) are generous and still ~1e-15 relative in float64.
        v_l = np.maximum(v - 4.0 * unit - 2.0 * np.spacing(np.where(np.isinf(v), 0.0, v)), 0.0)
        a = contract.max_accel
        a_l = None
        if a is not None:
            a_l = np.maximum(a - 16.0 * unit - 4.0 * np.spacing(np.where(np.isinf(a), 0.0, a)), 0.0)
        self.lo, self.hi, self.v, self.a = lo, hi, v, a
        self.lo_l, self.hi_l, self.v_l, self.a_l = lo_r, hi_r, v_l, a_l
        self.out_dtype = out
        # Computed states are rounded to the output dtype at once, so that later steps (and the
        # identity test against the TRUE limits) see exactly the values the robot will receive.
        self.out_type = None if out == np.float64 else out.type
        self.v_finite = bool(np.isfinite(v).any())


def _brake_limit(room: float, a: float) -> float:
    """Largest delta δ >= 0 from which a joint stops within ``room`` decelerating by ``a`` per step.

    The stopping distance after a step of δ is S(δ) = Σ_{k>=1} max(0, δ - k·a); we need
    δ + S(δ) <= room. δ + S(δ) is continuous and strictly increasing, piecewise linear with knots at
    δ = n·a where it equals a·n(n+1)/2, so it inverts in closed form.
    """
    if room <= 0.0:
        return 0.0
    if not math.isfinite(a):
        return room
    if a <= 0.0:
        return 0.0
    n = math.floor((math.sqrt(1.0 + 8.0 * room / a) - 1.0) / 2.0)
    return room / (n + 1) + a * n / 2.0


def _brake_limit_vec(room: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Vectorised :func:`_brake_limit` (used only to find steps that may need work)."""
    room = np.maximum(room, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        n = np.floor((np.sqrt(1.0 + 8.0 * room / a) - 1.0) / 2.0)
        out = room / (n + 1.0) + a * n / 2.0
    out = np.where(np.isinf(a), room, out)
    return np.where(a > 0.0, out, 0.0)


def _soft_interval(p: float, u: float | None, lo: float, hi: float, a: float) -> tuple[float, float]:
    """Delta interval allowed by the acceleration limit (u = previous delta, None if unknown) and by
    the braking envelope.

    If the two do not intersect the state is not viable (reached by an untouched compliant chunk, or
    by rounding when a previous step sat exactly on the envelope): then the point of the acceleration
    interval nearest the envelope is returned, i.e. brake as hard as the limit allows (best effort;
    the hard bounds clip afterwards keeps the position in bounds)."""
    sl, sh = (-math.inf, math.inf) if u is None else (u - a, u + a)
    if lo <= p <= hi:
        bl = -_brake_limit(p - lo, a)
        bh = _brake_limit(hi - p, a)
        if sl > bh:
            return sl, sl
        if sh < bl:
            return sh, sh
        sl, sh = max(sl, bl), min(sh, bh)
    return sl, sh


class Enforcer:
    """Stateful contract enforcement over successive (H, D) chunks of one session (not thread-safe:
    one instance per session).

    ``executed_steps`` K: how many leading steps of each chunk the robot executes (None = all). The
    carried state after a chunk is the enforced (or, in monitor mode, raw) action at index K-1 and
    the two before it (for acceleration/jerk across chunk boundaries).
    """

    def __init__(self, contract: Contract, mode: str = "clip", executed_steps: int | None = None) -> None:
        if not isinstance(contract, Contract):
            raise ValueError(f"Enforcer needs a Contract, got {type(contract).__name__}")
        check_mode(mode)
        if executed_steps is not None and (isinstance(executed_steps, bool) or int(executed_steps) != executed_steps
                                           or executed_steps < 1):
            raise ValueError(f"executed_steps must be a positive integer or None, got {executed_steps!r}")
        self.contract = contract
        self.mode = mode
        self.executed_steps = None if executed_steps is None else int(executed_steps)
        self._dim = contract.dim
        self._limits: dict[np.dtype, _Limits] = {}
        self._hist = np.empty((0, self._dim))  # last <= 3 executed actions, oldest first, float64
        self._last_horizon: int | None = None
        self._ext = np.empty((64, self._dim))  # scratch buffer: carried history + chunk, for differences

    # ------------------------------------------------------------------ state
    @property
    def last_action(self) -> np.ndarray | None:
        """(D,) float64 copy of the last executed, enforced action (the hold target), or None."""
        return self._hist[-1].copy() if len(self._hist) else None

    def reset(self, last_action: np.ndarray | None = None) -> None:
        """Forget the carried state (new episode); optionally seed it with the robot's current action.

        A given ``last_action`` must be a finite (D,) vector; it becomes the only history entry
        (velocity is checked against it, acceleration starts after two more steps).
        """
        self._last_horizon = None
        if last_action is None:
            self._hist = np.empty((0, self._dim))
            return
        a = np.asarray(last_action)
        if a.dtype.kind not in "iuf" or a.shape != (self._dim,) or not np.isfinite(a).all():
            raise ValueError(f"reset(last_action) needs a finite real ({self._dim},) vector, got {a.dtype} {a.shape}")
        self._hist = a.astype(np.float64).reshape(1, self._dim)

    def _limits_for(self, dtype: np.dtype) -> _Limits:
        lim = self._limits.get(dtype)
        if lim is None:
            lim = self._limits[dtype] = _Limits(self.contract, dtype)
        return lim

    # ------------------------------------------------------------------ holds
    def _hold_value(self, lim: _Limits, raw: np.ndarray | None) -> np.ndarray:
        if len(self._hist):
            target = self._hist[-1]
            if self.mode == "monitor":
                return target  # the robot is there already; moving it "into bounds" is not a hold
        elif raw is not None and raw.ndim == 2 and raw.shape[1] == self._dim:
            rows = np.flatnonzero(np.isfinite(raw).all(axis=1))
            target = raw[rows[0]] if rows.size else self.contract.midpoint
        else:
            target = self.contract.midpoint
        return np.clip(target, lim.lo_l, lim.hi_l)

    def hold_chunk(self, horizon: int, dim: int, dtype: Any) -> np.ndarray:
        """(horizon, dim) chunk repeating the last safe action (see module docstring when none).

        ``dim`` must equal the contract's D; ``dtype`` a real float dtype (others give float64).
        Does not change the carried state (the caller decides whether the hold is executed).
        """
        if dim != self._dim:
            raise ValueError(f"hold_chunk dim {dim} != contract dim {self._dim}")
        if int(horizon) < 1:
            raise ValueError(f"hold_chunk horizon must be >= 1, got {horizon}")
        dt = np.dtype(dtype) if np.dtype(dtype).kind == "f" else np.dtype(np.float64)
        lim = self._limits_for(dt)
        value = self._hold_value(lim, None)
        return np.tile(value.astype(lim.out_dtype), (int(horizon), 1))

    # ------------------------------------------------------------------ main entry
    def enforce(self, chunk: Any, chunk_index: int = 0, step_start: int = 0) -> EnforceResult:
        """Check and enforce one chunk; update the carried state; never returns NaN/Inf/a wrong shape.

        ``chunk``: array-like (H, D), real numeric. ``chunk_index``/``step_start`` only label the
        violation records (``step = step_start + index``).
        """
        chunk_index, step_start = int(chunk_index), int(step_start)
        # ---- dtype / shape / finiteness: these are never passed on, in any mode
        try:
            arr = np.asarray(chunk)
        except (ValueError, TypeError) as exc:  # ragged nested lists etc.
            return self._invalid(None, "shape", f"not an array: {exc}", chunk_index, step_start, math.nan, math.nan)
        kind = arr.dtype.kind
        if kind not in "iuf":
            return self._invalid(arr, "dtype", f"dtype {arr.dtype} is not real-numeric", chunk_index, step_start,
                                 math.nan, math.nan)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != self._dim:
            bad_ndim = arr.ndim != 2
            value = float(arr.ndim) if bad_ndim else float(arr.shape[1] if arr.shape[0] >= 1 else 0)
            limit = 2.0 if bad_ndim else float(self._dim if arr.shape[0] >= 1 else 1)
            return self._invalid(arr, "shape", f"shape {arr.shape} is not (H>=1, {self._dim})", chunk_index,
                                 step_start, value, limit)
        out_dtype = arr.dtype if kind == "f" and arr.dtype.itemsize <= 8 else np.dtype(np.float64)
        lim = self._limits_for(out_dtype)
        raw = arr.astype(np.float64, copy=False)
        H = raw.shape[0]
        self._last_horizon = H
        hist = self._hist
        if self._quick_ok(raw, hist, lim):  # False for NaN/Inf too, which are handled just below
            # Compliant (the common case): a bit-identical copy, no records, no per-step work.
            return self._finish(np.array(arr, dtype=out_dtype, copy=True, order="C"), raw, [], False, None,
                                unchanged=True)
        if not np.isfinite(raw).all():
            return self._non_finite(arr, raw, lim, chunk_index, step_start)
        violations = self._detect(raw, hist, lim, chunk_index, step_start)
        mode = self.mode
        if not violations or mode == "monitor":
            # Unchanged values keep the input dtype even when lim.out_dtype fell back to float64.
            out = np.array(arr, dtype=out_dtype, copy=True, order="C")
            return self._finish(out, raw, violations, False, None, unchanged=True)
        if mode == "reject":
            kinds = sorted({v.kind for v in violations}, key=_KIND_ORDER.__getitem__)
            return self._hold(H, lim, raw, violations, f"reject: {', '.join(kinds)} violation")
        enforced = self._clip(raw, hist, lim) if mode == "clip" else self._scale(raw, hist, lim)
        out = enforced.astype(lim.out_dtype, copy=False)
        if out is enforced:
            out = out.copy()
        return self._finish(out, raw, violations, False, None)

    # ------------------------------------------------------------------ internals
    def _finish(self, out: np.ndarray, raw: np.ndarray | None, violations: list[Violation], held: bool,
                reason: str | None, unchanged: bool = False) -> EnforceResult:
        H = len(out)
        if unchanged:
            modified = np.zeros(H, dtype=bool)
        elif raw is not None and raw.shape == out.shape:
            modified = (out != raw).any(axis=1)
        else:
            modified = np.ones(H, dtype=bool)
        k = H if self.executed_steps is None else min(self.executed_steps, H)
        if k >= 3:
            self._hist = out[k - 3:k].astype(np.float64)  # astype copies: the state never aliases output
        else:
            self._hist = np.concatenate([self._hist, out[:k].astype(np.float64)])[-3:]
        return EnforceResult(out, violations, modified, held, reason)

    def _hold(self, horizon: int, lim: _Limits, raw: np.ndarray | None, violations: list[Violation],
              reason: str) -> EnforceResult:
        value = self._hold_value(lim, raw)
        out = np.tile(value.astype(lim.out_dtype), (horizon, 1))
        return self._finish(out, raw, violations, True, reason)

    def _invalid(self, arr: np.ndarray | None, kind: str, reason: str, chunk_index: int, step_start: int,
                 value: float, limit: float) -> EnforceResult:
        if arr is not None and arr.ndim == 2 and arr.shape[0] >= 1:
            horizon = arr.shape[0]
        else:
            horizon = self._last_horizon or 1
        magnitude = abs(value - limit) if kind == "shape" and math.isfinite(value) else math.inf
        viol = [Violation(int(step_start), int(chunk_index), 0, -1, kind, value, limit, magnitude)]
        dt = arr.dtype if arr is not None and arr.dtype.kind == "f" and arr.dtype.itemsize <= 8 else np.float64
        lim = self._limits_for(np.dtype(dt))
        # raw=None: an unusable array gives no hold target; the midpoint or last action is used.
        return self._hold(horizon, lim, None, viol, f"{kind}: {reason}")

    def _non_finite(self, arr: np.ndarray, raw: np.ndarray, lim: _Limits, chunk_index: int,
                    step_start: int) -> EnforceResult:
        t_idx, j_idx = np.nonzero(~np.isfinite(raw))
        vals = raw[t_idx, j_idx].tolist()
        viol = [_violation(step_start + t, chunk_index, t, j, "non_finite", v, math.nan, math.inf)
                for t, j, v in zip(t_idx.tolist(), j_idx.tolist(), vals)]
        self._last_horizon = raw.shape[0]
        return self._hold(raw.shape[0], lim, raw, viol, f"non_finite: {len(viol)} NaN/Inf values")

    def _quick_ok(self, raw: np.ndarray, hist: np.ndarray, lim: _Limits) -> bool:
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
        ext = self._ext
        if ext.shape[0] < k + H:
            ext = self._ext = np.empty((k + H + 8, self._dim))
        ext[:k] = hist
        ext[k:k + H] = raw
        ext = ext[:k + H]
        d1 = ext[1:] - ext[:-1]
        if lim.v_finite and not (lim.v - np.abs(d1)).min() >= 0.0:
            return False
        a, jk = lim.a, self.contract.max_jerk
        if len(d1) < 2 or (a is None and jk is None):
            return True
        d2 = d1[1:] - d1[:-1]
        if a is not None and not (a - np.abs(d2)).min() >= 0.0:
            return False
        if jk is not None and len(d2) >= 2 and not (jk - np.abs(d2[1:] - d2[:-1])).min() >= 0.0:
            return False
        return True

    def _detect(self, raw: np.ndarray, hist: np.ndarray, lim: _Limits, chunk_index: int,
                step_start: int) -> list[Violation]:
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
        for order, limit in ((1, lim.v), (2, lim.a), (3, self.contract.max_jerk)):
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
        return [_violation(step_start + t, chunk_index, t, j, KINDS[kc], val, li, mg)
                for t, j, kc, val, li, mg in zip(*cols)]

    @staticmethod
    def _needs_work(raw: np.ndarray, hist: np.ndarray, lim: _Limits) -> np.ndarray:
        """(H, D) bool: steps where enforcement may differ from the raw value, judged against the raw
        predecessors (carried history first): a broken bound/velocity/acceleration limit, or (with an
        acceleration limit) a delta outside the braking envelope. Conservative: flagging a step only
        costs time, the step function is the identity on a compliant, viable step."""
        k = hist.shape[0]
        H = raw.shape[0]
        ext = np.concatenate([hist, raw]) if k else raw
        d1 = ext[1:] - ext[:-1]
        bad = (raw < lim.lo) | (raw > lim.hi)
        start = max(0, 1 - k)
        m = H - start
        if m > 0:
            dd = d1[len(d1) - m:]
            bad[start:] |= np.abs(dd) > lim.v
            if lim.a_l is not None:
                prev = ext[len(ext) - 1 - m:-1]
                up = _brake_limit_vec(lim.hi_l - prev, lim.a_l) * (1.0 - 1e-9)
                dn = _brake_limit_vec(prev - lim.lo_l, lim.a_l) * (1.0 - 1e-9)
                bad[start:] |= (dd > up) | (-dd > dn)
        if lim.a is not None and len(d1) > 1:
            d2 = d1[1:] - d1[:-1]
            start = max(0, 2 - k)
            if H - start > 0:
                bad[start:] |= np.abs(d2[len(d2) - (H - start):]) > lim.a
        return bad

    def _clip(self, raw: np.ndarray, hist: np.ndarray, lim: _Limits) -> np.ndarray:
        """Sequential clip (joints are independent), computed only where it can differ from raw."""
        bad = self._needs_work(raw, hist, lim)
        out = raw.copy()
        H = raw.shape[0]
        use_a = lim.a_l is not None
        rnd = lim.out_type
        cols = np.flatnonzero(bad.any(axis=0))
        if not use_a and cols.size >= 4:
            # Many joints to fix: one numpy step over all of them beats per-joint scalar loops.
            out[:, cols] = _clip_columns(raw[:, cols], hist[:, cols], bad[:, cols].any(axis=1), lim, cols)
            return out
        for j in cols.tolist():
            steps = np.flatnonzero(bad[:, j]).tolist()
            r = raw[:, j].tolist()
            x = list(r)
            h = hist[:, j].tolist()
            lims = (float(lim.lo_l[j]), float(lim.hi_l[j]), float(lim.v_l[j]),
                    float(lim.a_l[j]) if use_a else math.inf, float(lim.v[j]),
                    float(lim.a[j]) if use_a else math.inf)
            si = 0
            t = steps[0]
            while t < H:
                # Predecessors from the enforced sequence (or the carried history before the chunk).
                p = x[t - 1] if t >= 1 else (h[-1] if h else None)
                if t >= 2:
                    pp = x[t - 2]
                elif t == 1:
                    pp = h[-1] if h else None
                else:
                    pp = h[-2] if len(h) >= 2 else None
                y = _clip_step(r[t], p, pp, *lims)
                if rnd is not None and y != r[t]:
                    y = float(rnd(y))
                x[t] = y
                # Re-converged with the raw sequence: same state, so every step up to the next flagged
                # one is compliant and viable and stays raw. Jump there.
                if y == r[t] and (not use_a or t == 0 or x[t - 1] == r[t - 1]):
                    while si < len(steps) and steps[si] <= t:
                        si += 1
                    if si >= len(steps):
                        break
                    t = steps[si]
                else:
                    t += 1
            out[:, j] = x
        return out

    def _scale(self, raw: np.ndarray, hist: np.ndarray, lim: _Limits) -> np.ndarray:
        """Sequential direction-preserving scale, computed only from steps that can differ."""
        bad = self._needs_work(raw, hist, lim).any(axis=1)
        steps = np.flatnonzero(bad).tolist()
        out = raw.copy()
        if not steps:  # only jerk (detect-only) was violated
            return out
        H = raw.shape[0]
        use_a = lim.a_l is not None
        rnd = lim.out_type
        si = 0
        t = steps[0]
        while t < H:
            p = out[t - 1] if t >= 1 else (hist[-1] if len(hist) else None)
            if t >= 2:
                pp = out[t - 2]
            elif t == 1:
                pp = hist[-1] if len(hist) else None
            else:
                pp = hist[-2] if len(hist) >= 2 else None
            y = _scale_step(raw[t], p, pp, lim)
            if rnd is not None:
                y = y.astype(rnd).astype(np.float64)
            out[t] = y
            if (y == raw[t]).all() and (not use_a or t == 0 or (out[t - 1] == raw[t - 1]).all()):
                while si < len(steps) and steps[si] <= t:
                    si += 1
                if si >= len(steps):
                    break
                t = steps[si]
            else:
                t += 1
        return out


def _clip_columns(r: np.ndarray, hist: np.ndarray, flagged: np.ndarray, lim: _Limits, cols: np.ndarray) -> np.ndarray:
    """Clip mode without acceleration limits over several joints at once, step by step.

    Bit-identical to :func:`_clip_step` per joint (same operations, same order); steps where every
    joint has re-converged with the raw sequence are skipped up to the next flagged step.
    """
    lo, hi, v, vt = lim.lo_l[cols], lim.hi_l[cols], lim.v_l[cols], lim.v[cols]
    rnd = lim.out_type
    x = r.copy()
    H = r.shape[0]
    steps = np.flatnonzero(flagged).tolist()
    si = 0
    t = steps[0]
    while t < H:
        p = x[t - 1] if t >= 1 else (hist[-1] if len(hist) else None)
        rt = r[t]
        b = np.minimum(np.maximum(rt, lo), hi)
        if p is None:
            y = b
        else:
            y = np.minimum(np.maximum(np.minimum(np.maximum(b, p - v), p + v), lo), hi)
            y = np.where((b == rt) & (np.abs(rt - p) <= vt), rt, y)
        if rnd is not None:
            y = np.where(y == rt, rt, y.astype(rnd).astype(np.float64))
        x[t] = y
        if (y == rt).all():
            while si < len(steps) and steps[si] <= t:
                si += 1
            if si >= len(steps):
                break
            t = steps[si]
        else:
            t += 1
    return x


def _clip_step(r: float, p: float | None, pp: float | None, lo: float, hi: float, v: float, a: float,
               v_true: float, a_true: float) -> float:
    """One joint, one step of clip mode.

    Identity when the step complies with the TRUE limits (and lies in the braking envelope);
    otherwise clamped with the internal (tightened) limits ``lo, hi, v, a``.
    """
    b = lo if r < lo else (hi if r > hi else r)
    if p is None:
        return b
    d = r - p
    if a != math.inf:
        u = None if pp is None else p - pp
        sl, sh = _soft_interval(p, u, lo, hi, a)
        if b == r and abs(d) <= v_true and (u is None or abs(d - u) <= a_true) and sl <= d <= sh:
            return r
        # Window form (not p + clip(δ)): an inactive clamp returns b exactly.
        b = min(max(b, p + sl), p + sh)
    elif b == r and abs(d) <= v_true:
        return r
    x = min(max(b, p - v), p + v)
    return lo if x < lo else (hi if x > hi else x)


def _scale_step(r: np.ndarray, p: np.ndarray | None, pp: np.ndarray | None, lim: _Limits) -> np.ndarray:
    """One step of scale mode, vector over joints; identity on a compliant (TRUE limits), viable step."""
    lo, hi, v = lim.lo_l, lim.hi_l, lim.v_l
    b = np.clip(r, lo, hi)
    if p is None:
        return b
    use_a = lim.a_l is not None
    d = b - p
    ad = np.abs(d)
    in_bounds = bool((b == r).all())
    if use_a:
        a = lim.a_l
        u = None if pp is None else p - pp
        sl = np.empty_like(p)
        sh = np.empty_like(p)
        for j in range(len(p)):
            sl[j], sh[j] = _soft_interval(float(p[j]), None if u is None else float(u[j]), float(lo[j]),
                                          float(hi[j]), float(a[j]))
        if (in_bounds and (ad <= lim.v).all() and (u is None or (np.abs(d - u) <= lim.a).all())
                and ((sl <= d) & (d <= sh)).all()):
            return r.copy()
    elif in_bounds and (ad <= lim.v).all():
        return r.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        s_v = float(np.min(np.where(ad > v, v / ad, 1.0)))
    if not use_a:
        x = b if s_v >= 1.0 else p + s_v * d
    else:
        # Factors s with s·d_j inside [sl_j, sh_j] for every joint, intersected with [0, s_v].
        s_lo, s_hi = 0.0, s_v
        pos, neg, zero = d > 0, d < 0, d == 0
        if zero.any() and ((sl[zero] > 0) | (sh[zero] < 0)).any():
            s_lo, s_hi = 1.0, 0.0  # a joint that must move cannot be reached by scaling a zero delta
        else:
            if pos.any():
                s_lo = max(s_lo, float(np.max(sl[pos] / d[pos])))
                s_hi = min(s_hi, float(np.min(sh[pos] / d[pos])))
            if neg.any():
                s_lo = max(s_lo, float(np.max(sh[neg] / d[neg])))
                s_hi = min(s_hi, float(np.min(sl[neg] / d[neg])))
        if s_lo <= s_hi:
            x = b if s_hi >= 1.0 else p + s_hi * d
        else:
            # Direction cannot be kept within the acceleration limit: per-joint clamp (best effort).
            x = np.minimum(np.maximum(b, p + sl), p + sh)
    x = np.minimum(np.maximum(x, p - v), p + v)
    return np.clip(x, lo, hi)
