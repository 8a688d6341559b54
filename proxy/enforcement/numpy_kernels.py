"""Clip and scale kernels of the enforcer, and the dtype-exact limits they use (the hard tier only).

The clip and scale modes (``modes.py``) correct a chunk with :func:`clip_chunk` / :func:`scale_chunk`;
this module holds the per-step arithmetic, which is where correctness is subtle:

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

import numpy as np

from safecontract.proxy.contract.model import Contract

__all__ = ["KernelBuffers", "Limits", "brake_limit", "clip_chunk", "kind_counts", "needs_work", "pack_limits",
           "room_for", "scale_chunk"]

class Limits:
    """Contract limits as used internally for one output dtype (see module docstring, Exactness).

    ``lo/hi/v/a``: the true limits; ``*_l``: internal ones. Bounds are rounded inward to the output
    dtype; rate limits are tightened by a few ulps of the largest |bound| of the joint (an upper bound
    on any |action| the enforcer computes). So a joint whose |bound| / max_delta exceeds ~1e14
    (float64) or ~1e5 (float32) has no room for rounding and its computed steps become holds (delta
    0): such a limit is not representable at that magnitude anyway.
    """

    __slots__ = ("a", "a_l", "hi", "hi_l", "lo", "lo_l", "out_dtype", "out_type", "v", "v_finite", "v_l")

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


def pack_limits(lim: Limits, max_jerk: np.ndarray | None, mode_code: int) -> tuple[np.ndarray, np.ndarray]:
    """The (11, D) limit rows (inf = no limit) and the (10,) ``io`` array (four flags, then room for six
    stats) of ``numba_kernels.enforce_kernel``; ``mode_code``: the mode's ``numba_kernels.MODE_CODES`` entry."""
    inf = np.full(lim.lo.shape, np.inf)
    a_l = inf if lim.a_l is None else lim.a_l
    rows = (lim.lo, lim.hi, lim.v, inf if lim.a is None else lim.a, inf if max_jerk is None else max_jerk,
            lim.lo_l, lim.hi_l, lim.v_l, a_l,
            room_for(lim.v * (1.0 + 2e-8), a_l), room_for((lim.v + a_l) * (1.0 + 1e-9), a_l))
    flags = (lim.a is not None, max_jerk is not None, mode_code, lim.out_type is np.float32)
    io = np.zeros(10)
    io[:4] = flags
    return np.ascontiguousarray(np.vstack(rows), dtype=np.float64), io


class KernelBuffers:
    """Scratch of ``enforce_kernel`` for one chunk shape, reused: records go to one (4·H·D, 8) int64 block,
    a row per record (step, chunk, index, joint, kind, then value, limit, magnitude as float64 bits); ``modified`` is
    the per-step flags of ``Enforcer.enforce_fast``, which returns only their count."""

    __slots__ = ("modified", "rec", "shape")

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self.rec = np.empty((4 * shape[0] * shape[1], 8), dtype=np.int64)
        self.modified = np.empty(shape[0], dtype=np.bool_)  # (H,) for callers that do not keep it


def kind_counts(bounds: float, velocity: float, acceleration: float, jerk: float) -> dict[str, int]:
    """The kernel's record counts as ``ViolationTable.counts()`` gives them (ifs: half a comprehension's cost)."""
    counts = {"bounds": int(bounds)} if bounds else {}
    if velocity:
        counts["velocity"] = int(velocity)
    if acceleration:
        counts["acceleration"] = int(acceleration)
    if jerk:
        counts["jerk"] = int(jerk)
    return counts


def room_for(delta: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(D,) room to a bound from which ``brake_limit(room, a) >= delta``: delta + Σ_k max(0, delta - k·a)
    (the inverse of brake_limit), widened by 1e-9 for rounding; inf where it is not finite or a <= 0."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        n = np.floor(delta / a)
        room = (delta + n * delta - a * n * (n + 1.0) / 2.0) * (1.0 + 1e-9)
    return np.where(np.isfinite(room) & (a > 0) & np.isfinite(a), room, np.inf)


def brake_limit(room: float, a: float) -> float:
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
    """Vectorised :func:`brake_limit` (used only to find steps that may need work)."""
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
        bl = -brake_limit(p - lo, a)
        bh = brake_limit(hi - p, a)
        if sl > bh:
            return sl, sl
        if sh < bl:
            return sh, sh
        sl, sh = max(sl, bl), min(sh, bh)
    return sl, sh


def needs_work(raw: np.ndarray, hist: np.ndarray, lim: Limits) -> np.ndarray:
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

def clip_chunk(raw: np.ndarray, hist: np.ndarray, lim: Limits) -> np.ndarray:
    """Sequential clip (joints are independent), computed only where it can differ from raw."""
    bad = needs_work(raw, hist, lim)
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

def scale_chunk(raw: np.ndarray, hist: np.ndarray, lim: Limits) -> np.ndarray:
    """Sequential direction-preserving scale, computed only from steps that can differ."""
    bad = needs_work(raw, hist, lim).any(axis=1)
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


def _clip_columns(r: np.ndarray, hist: np.ndarray, flagged: np.ndarray, lim: Limits, cols: np.ndarray) -> np.ndarray:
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


def _scale_step(r: np.ndarray, p: np.ndarray | None, pp: np.ndarray | None, lim: Limits) -> np.ndarray:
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
