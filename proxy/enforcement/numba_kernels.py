"""Compiled enforcement kernel (numba): violation records and the clip / scale recurrences in one call.

Imported only through ``safecontract.proxy.jit`` (this module imports numba). Over 400 lines on
purpose: numba's on-disk cache is keyed by the file of the function compiled, so a kernel must call
only kernels of its own file (an edit elsewhere would leave stale machine code in the cache). ``enforce_kernel`` is a
line-by-line port of the numpy reference (``violations.detect_violations`` and
``numpy_kernels.clip_chunk`` / ``scale_chunk`` with their per-step functions): the same float
operations in the same order, so its results are bit-identical (``tests/test_kernels.py``).
Python's ``min``/``max`` and numpy's ``clip`` are spelled out (``_mn``/``_mx``/``_clip``) so that
ties resolve exactly as in the reference.

Arguments (all C-contiguous float64 unless said): ``raw`` (H, D); ``hist`` (k <= 3, D) the carried
executed actions; ``lim`` (11, D) rows = lo, hi, v, a, jerk (true limits; inf where none), lo_l,
hi_l, v_l, a_l (internal limits, see ``numpy_kernels.Limits``), and two rooms to the bounds
beyond which the braking limit cannot bind (``numpy_kernels.pack_limits``; they only skip square
roots whose outcome is certain); ``io`` float64 (10,): in 0-3 the flags (has_accel, has_jerk, the
mode's code in ``MODE_CODES``, round_to_float32), 4-9 ``stats`` (below); outputs ``out``
(H, D), ``rec`` int64 (4·H·D, 8): a row per record (one cache line), columns 0-4 = step (``step0`` +
index), chunk, index, joint, kind, columns 5-7 the float64 bits of value, limit, magnitude;
``modified`` (H,) bool and ``stats`` = (steps changed, max |out - raw|, then the number of records
of each kind: bounds, velocity, acceleration, jerk). Returns the number of records (sorted by index,
joint, kind), or -1 when ``raw`` has a NaN/Inf (nothing written; the caller's
non-finite path handles it).

The modes it computes are ``COMPUTES["mode"]`` (read by ``safecontract.proxy.jit.computes``); the
enforcer runs any other mode on the numpy reference. Adding one here: its code in ``MODE_CODES``, its
branch in ``enforce_kernel``, a run in ``warm``; the equivalence tests cover every declared mode.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["MODE_CODES", "enforce_kernel"]

_RECORD, _CLIP, _SCALE = 0, 1, 2
#: mode name -> what the kernel does with a violating chunk: records only (``_RECORD``: the actions stay raw;
#: monitor mode, and reject mode, which the enforcer then holds), or the clip / scale recurrence.
MODE_CODES: dict[str, int] = {"monitor": _RECORD, "clip": _CLIP, "scale": _SCALE, "reject": _RECORD}
COMPUTES: dict[str, tuple[str, ...]] = {"mode": tuple(MODE_CODES)}

_OPTS = dict(cache=True, nogil=True, error_model="numpy")
# Per-step helpers that take arrays are inlined: a call would pay two atomic reference-count updates per array.
_INLINE = dict(_OPTS, inline="always")
_INF = math.inf


@njit(**_OPTS)
def _mx(a: float, b: float) -> float:  # Python's max(a, b)
    return b if b > a else a


@njit(**_OPTS)
def _mn(a: float, b: float) -> float:  # Python's min(a, b)
    return b if b < a else a


@njit(**_OPTS)
def _clip(x: float, lo: float, hi: float) -> float:  # numpy's clip for floats: MIN(MAX(x, lo), hi)
    m = x if x > lo else lo
    return m if m < hi else hi


@njit(**_OPTS)
def _brake_limit(room: float, a: float) -> float:
    if room <= 0.0:
        return 0.0
    if not math.isfinite(a):
        return room
    if a <= 0.0:
        return 0.0
    n = math.floor((math.sqrt(1.0 + 8.0 * room / a) - 1.0) / 2.0)
    return room / (n + 1) + a * n / 2.0


@njit(**_OPTS)
def _brake_limit_vec(room: float, a: float) -> float:  # numpy_kernels._brake_limit_vec, one element
    room = room if room >= 0.0 else 0.0
    if a == _INF:
        return room
    if not a > 0.0:
        return 0.0
    n = np.floor((np.sqrt(1.0 + 8.0 * room / a) - 1.0) / 2.0)
    return room / (n + 1.0) + a * n / 2.0


@njit(**_OPTS)
def _soft_interval(p: float, has_u: bool, u: float, lo: float, hi: float, a: float) -> tuple[float, float]:
    if has_u:
        sl, sh = u - a, u + a
    else:
        sl, sh = -_INF, _INF
    if lo <= p <= hi:
        bl = -_brake_limit(p - lo, a)
        bh = _brake_limit(hi - p, a)
        if sl > bh:
            return sl, sl
        if sh < bl:
            return sh, sh
        sl, sh = _mx(sl, bl), _mn(sh, bh)
    return sl, sh


@njit(**_OPTS)
def _soft_interval_fast(p: float, has_u: bool, u: float, lo: float, hi: float, a: float, v_true: float,
                        room_min: float) -> tuple[float, float]:
    """_soft_interval, skipping the two braking limits (a square root each) when they cannot bind:
    with |u| <= v_true and at least ``room_min`` to both bounds, both exceed v_true + a (``room_min``
    is where brake_limit reaches that, with a margin), so the result is the acceleration window."""
    if has_u and abs(u) <= v_true and hi - p >= room_min and p - lo >= room_min:
        return u - a, u + a
    return _soft_interval(p, has_u, u, lo, hi, a)


@njit(**_OPTS)
def _clip_step(r: float, has_p: bool, p: float, has_pp: bool, pp: float, lo: float, hi: float, v: float,
               a: float, v_true: float, a_true: float, room_min: float) -> float:
    b = lo if r < lo else (hi if r > hi else r)
    if not has_p:
        return b
    d = r - p
    if a != _INF:
        u = p - pp if has_pp else 0.0
        sl, sh = _soft_interval_fast(p, has_pp, u, lo, hi, a, v_true, room_min)
        if b == r and abs(d) <= v_true and (not has_pp or abs(d - u) <= a_true) and sl <= d <= sh:
            return r
        b = _mn(_mx(b, p + sl), p + sh)
    elif b == r and abs(d) <= v_true:
        return r
    x = _mn(_mx(b, p - v), p + v)
    return lo if x < lo else (hi if x > hi else x)


@njit(**_OPTS)
def _detect(ext: np.ndarray, k: int, lim: np.ndarray, has_a: bool, has_j: bool, step0: int, chunk: int,
            rec_i: np.ndarray, rec_f: np.ndarray, marks: np.ndarray) -> int:
    """violations.detect_violations; ``ext`` = [hist; raw] (k history rows).

    A branch-free pass marks each (step, joint) with a bit per broken limit (bits 0-3: bounds,
    velocity, acceleration, jerk; vectorised over the joints) and bit 4 where _bad_at must run the
    braking test; a second pass writes the records of the marked ones in (index, joint, kind) order.
    The differences are iterated exactly as np.diff does (d2 = d1_t - d1_{t-1}, d3 = d2_t - d2_{t-1}).
    The first pass also checks finiteness (x - x == 0 is False for NaN and ±Inf): -1, no records.
    """
    d = ext.shape[1]
    h = ext.shape[0] - k
    fin = True
    for t in range(h):
        e = k + t
        for j in range(d):
            x = ext[e, j]
            fin &= x - x == 0.0
            m = np.uint8((x < lim[0, j]) | (x > lim[1, j]))
            if e >= 1:
                d1 = x - ext[e - 1, j]
                m |= np.uint8(abs(d1) > lim[2, j]) << 1
                if e >= 2:
                    d1p = ext[e - 1, j] - ext[e - 2, j]
                    d2 = d1 - d1p
                    m |= np.uint8(has_a & (abs(d2) > lim[3, j])) << 2
                    if e >= 3:
                        d2p = d1p - (ext[e - 2, j] - ext[e - 3, j])
                        m |= np.uint8(has_j & (abs(d2 - d2p) > lim[4, j])) << 3
                # bit 4: the braking test of _bad_at may flag this step (a bound within lim[9] of the
                # predecessor); computed here, branch-free, so that its scans skip the others at once
                prev = ext[e - 1, j]
                m |= np.uint8(has_a & ((lim[6, j] - prev < lim[9, j]) | (prev - lim[5, j] < lim[9, j]))) << 4
            marks[t, j] = m
    if not fin:
        return -1
    n = 0
    for t in range(h):
        e = k + t
        for j in range(d):
            m = marks[t, j]
            if (m & 15) == 0:  # (bit 4 is not a violation)
                continue
            x = ext[e, j]
            if m & 1:
                side = lim[0, j] if x < lim[0, j] else lim[1, j]
                rec_i[n, 0], rec_i[n, 1], rec_i[n, 2], rec_i[n, 3], rec_i[n, 4] = step0 + t, chunk, t, j, 0
                rec_f[n, 0], rec_f[n, 1], rec_f[n, 2] = x, side, abs(x - side)
                n += 1
            d1 = x - ext[e - 1, j] if e >= 1 else 0.0
            if m & 2:
                rec_i[n, 0], rec_i[n, 1], rec_i[n, 2], rec_i[n, 3], rec_i[n, 4] = step0 + t, chunk, t, j, 1
                rec_f[n, 0], rec_f[n, 1], rec_f[n, 2] = d1, lim[2, j], abs(d1) - lim[2, j]
                n += 1
            if m & 12:
                d1p = ext[e - 1, j] - ext[e - 2, j]
                d2 = d1 - d1p
                if m & 4:
                    rec_i[n, 0], rec_i[n, 1], rec_i[n, 2], rec_i[n, 3], rec_i[n, 4] = step0 + t, chunk, t, j, 2
                    rec_f[n, 0], rec_f[n, 1], rec_f[n, 2] = d2, lim[3, j], abs(d2) - lim[3, j]
                    n += 1
                if m & 8:
                    d3 = d2 - (d1p - (ext[e - 2, j] - ext[e - 3, j]))
                    rec_i[n, 0], rec_i[n, 1], rec_i[n, 2], rec_i[n, 3], rec_i[n, 4] = step0 + t, chunk, t, j, 3
                    rec_f[n, 0], rec_f[n, 1], rec_f[n, 2] = d3, lim[4, j], abs(d3) - lim[4, j]
                    n += 1
    return n


@njit(**_OPTS)
def _needs_work(ext: np.ndarray, k: int, lim: np.ndarray, has_a: bool, marks: np.ndarray, bad: np.ndarray) -> None:
    """numpy_kernels.needs_work, element by element (same arithmetic). Its bounds, velocity and
    acceleration tests are _detect's marks (bits 0-2, the same comparisons); what is left is the
    braking test, needed only where none of those flagged the step."""
    d = ext.shape[1]
    h = ext.shape[0] - k
    for t in range(h):
        e = k + t
        for j in range(d):
            m = marks[t, j]
            b = (m & 7) != 0
            # the braking test: skipped when already flagged, or when both rooms are at least
            # lim[9] (where the braking limit exceeds the velocity limit, so it cannot flag |dd| <= v)
            if has_a and not b and e >= 1:
                prev = ext[e - 1, j]
                if not (lim[6, j] - prev >= lim[9, j] and prev - lim[5, j] >= lim[9, j]):
                    dd = ext[e, j] - prev
                    up = _brake_limit_vec(lim[6, j] - prev, lim[8, j]) * (1.0 - 1e-9)
                    dn = _brake_limit_vec(prev - lim[5, j], lim[8, j]) * (1.0 - 1e-9)
                    b = dd > up or -dd > dn
            bad[t, j] = b



@njit(**_OPTS)
def _bad_at(ext: np.ndarray, k: int, lim: np.ndarray, has_a: bool, marks: np.ndarray, t: int, j: int) -> bool:
    """One element of _needs_work (the same test), for the clip recurrence's scans: it reads only the
    elements it skips over, so elements inside a run of corrected steps are never tested. The room
    test that guards the braking test (``not (hi_l - prev >= lim[9] and prev - lo_l >= lim[9])``,
    prev finite) is _detect's bit 4, so most elements cost one load of their mark."""
    m = marks[t, j]
    if (m & 7) != 0:
        return True
    if m & 16:  # has_a, a predecessor, and a bound within lim[9] of it (_detect's bit 4)
        e = k + t
        prev = ext[e - 1, j]
        dd = ext[e, j] - prev
        up = _brake_limit_vec(lim[6, j] - prev, lim[8, j]) * (1.0 - 1e-9)
        dn = _brake_limit_vec(prev - lim[5, j], lim[8, j]) * (1.0 - 1e-9)
        return dd > up or -dd > dn
    return False


@njit(**_OPTS)
def _clip_chunk(raw: np.ndarray, hist: np.ndarray, ext: np.ndarray, lim: np.ndarray, has_a: bool, round32: bool,
                out: np.ndarray, marks: np.ndarray, modified: np.ndarray) -> float:
    """numpy_kernels.clip_chunk: per joint, computed only from its flagged steps on (the jumps of the
    reference skip only steps where the recurrence is the identity, so per joint equals per step).
    Marks ``modified[t]`` (all False on entry) for the steps it changes; returns max |out - raw|
    (only written elements can differ, and a max is exact in any order)."""
    h, d = raw.shape
    k = hist.shape[0]
    worst = 0.0
    for j in range(d):
        nxt = 0
        while nxt < h and not _bad_at(ext, k, lim, has_a, marks, nxt, j):
            nxt += 1
        if nxt >= h:
            continue
        lo, hi, v, vt = lim[5, j], lim[6, j], lim[7, j], lim[2, j]
        a = lim[8, j] if has_a else _INF
        at = lim[3, j] if has_a else _INF
        room_min = lim[10, j]
        t = nxt
        while t < h:
            if t >= 1:
                has_p, p = True, out[t - 1, j]
            else:
                has_p, p = k >= 1, (hist[k - 1, j] if k >= 1 else 0.0)
            if t >= 2:
                has_pp, pp = True, out[t - 2, j]
            elif t == 1:
                has_pp, pp = k >= 1, (hist[k - 1, j] if k >= 1 else 0.0)
            else:
                has_pp, pp = k >= 2, (hist[k - 2, j] if k >= 2 else 0.0)
            r = raw[t, j]
            y = _clip_step(r, has_p, p, has_pp, pp, lo, hi, v, a, vt, at, room_min)
            if round32 and y != r:
                y = np.float64(np.float32(y))
            out[t, j] = y
            if y != r:
                modified[t] = True
                c = abs(y - r)
                worst = c if c > worst else worst
            if y == r and (not has_a or t == 0 or out[t - 1, j] == raw[t - 1, j]):
                t += 1
                while t < h and not _bad_at(ext, k, lim, has_a, marks, t, j):
                    t += 1
            else:
                t += 1
    return worst


@njit(**_OPTS)
def _scale_chunk(raw: np.ndarray, hist: np.ndarray, ext: np.ndarray, lim: np.ndarray, has_a: bool, round32: bool,
                 out: np.ndarray, bad: np.ndarray, marks: np.ndarray, modified: np.ndarray) -> float:
    """numpy_kernels.scale_chunk with _scale_step (one factor per step, vector over joints); marks
    ``modified`` and returns max |out - raw| as _clip_chunk does."""
    h, d = raw.shape
    k = hist.shape[0]
    _needs_work(ext, k, lim, has_a, marks, bad)
    flagged = np.zeros(h, dtype=np.bool_)
    for t in range(h):
        for j in range(d):
            if bad[t, j]:
                flagged[t] = True
                break
    t = 0
    while t < h and not flagged[t]:
        t += 1
    sl = np.empty(d)
    sh = np.empty(d)
    dv = np.empty(d)
    x = np.empty(d)
    worst = 0.0
    while t < h:
        if t >= 1:
            has_p, pr = True, out[t - 1]
        else:
            has_p, pr = k >= 1, hist[k - 1] if k >= 1 else raw[0]
        if t >= 2:
            has_pp, ppr = True, out[t - 2]
        elif t == 1:
            has_pp, ppr = k >= 1, hist[k - 1] if k >= 1 else raw[0]
        else:
            has_pp, ppr = k >= 2, hist[k - 2] if k >= 2 else raw[0]
        _scale_step(raw[t], has_p, pr, has_pp, ppr, lim, has_a, sl, sh, dv, x)
        same = True
        for j in range(d):
            y = np.float64(np.float32(x[j])) if round32 else x[j]
            out[t, j] = y
            if y != raw[t, j]:
                same = False
                c = abs(y - raw[t, j])
                worst = c if c > worst else worst
        if not same:
            modified[t] = True
        if same and (not has_a or t == 0 or _rows_equal(out, raw, t - 1)):
            t += 1
            while t < h and not flagged[t]:
                t += 1
        else:
            t += 1
    return worst


@njit(**_INLINE)
def _rows_equal(a: np.ndarray, b: np.ndarray, t: int) -> bool:
    for j in range(a.shape[1]):  # noqa: SIM110  (a generator is not compiled as well as this loop)
        if a[t, j] != b[t, j]:
            return False
    return True


@njit(**_INLINE)
def _scale_step(r: np.ndarray, has_p: bool, p: np.ndarray, has_pp: bool, pp: np.ndarray, lim: np.ndarray,
                has_a: bool, sl: np.ndarray, sh: np.ndarray, dv: np.ndarray, x: np.ndarray) -> None:
    """numpy_kernels._scale_step; writes the step into ``x`` (sl, sh, dv: scratch)."""
    n = r.shape[0]
    for j in range(n):
        x[j] = _clip(r[j], lim[5, j], lim[6, j])  # b
    if not has_p:
        return
    in_bounds = True
    ok_v = True
    for j in range(n):
        dv[j] = x[j] - p[j]
        in_bounds = in_bounds and x[j] == r[j]
        ok_v = ok_v and abs(dv[j]) <= lim[2, j]
    if has_a:
        ok_a = True
        for j in range(n):
            u = p[j] - pp[j] if has_pp else 0.0
            sl[j], sh[j] = _soft_interval_fast(p[j], has_pp, u, lim[5, j], lim[6, j], lim[8, j], lim[2, j],
                                               lim[10, j])
            if has_pp and not abs(dv[j] - u) <= lim[3, j]:
                ok_a = False
            if not (sl[j] <= dv[j] and dv[j] <= sh[j]):
                ok_a = False
        if in_bounds and ok_v and ok_a:
            for j in range(n):
                x[j] = r[j]
            return
    elif in_bounds and ok_v:
        for j in range(n):
            x[j] = r[j]
        return
    s_v = _INF
    for j in range(n):
        ad = abs(dv[j])
        s_v = min(s_v, lim[7, j] / ad if ad > lim[7, j] else 1.0)
    if not has_a:
        if s_v < 1.0:
            for j in range(n):
                x[j] = p[j] + s_v * dv[j]
    else:
        s_lo, s_hi = 0.0, s_v
        blocked = False
        for j in range(n):
            if dv[j] == 0 and (sl[j] > 0 or sh[j] < 0):
                blocked = True
        if blocked:
            s_lo, s_hi = 1.0, 0.0
        else:
            lo_pos, hi_pos, lo_neg, hi_neg = -_INF, _INF, -_INF, _INF
            any_pos = any_neg = False
            for j in range(n):
                if dv[j] > 0:
                    any_pos = True
                    lo_pos = max(lo_pos, sl[j] / dv[j])
                    hi_pos = min(hi_pos, sh[j] / dv[j])
                elif dv[j] < 0:
                    any_neg = True
                    lo_neg = max(lo_neg, sh[j] / dv[j])
                    hi_neg = min(hi_neg, sl[j] / dv[j])
            if any_pos:
                s_lo, s_hi = _mx(s_lo, lo_pos), _mn(s_hi, hi_pos)
            if any_neg:
                s_lo, s_hi = _mx(s_lo, lo_neg), _mn(s_hi, hi_neg)
        if s_lo <= s_hi:
            if s_hi < 1.0:
                for j in range(n):
                    x[j] = p[j] + s_hi * dv[j]
        else:
            for j in range(n):
                x[j] = _npmin(_npmax(x[j], p[j] + sl[j]), p[j] + sh[j])
    for j in range(n):
        v = lim[7, j]
        x[j] = _clip(_npmin(_npmax(x[j], p[j] - v), p[j] + v), lim[5, j], lim[6, j])


@njit(**_OPTS)
def _npmax(a: float, b: float) -> float:  # np.maximum (no NaN here)
    return a if a >= b else b


@njit(**_OPTS)
def _npmin(a: float, b: float) -> float:  # np.minimum (no NaN here)
    return a if a <= b else b


@njit(**_OPTS)
def enforce_kernel(raw: np.ndarray, hist: np.ndarray, lim: np.ndarray, step0: int, chunk: int, out: np.ndarray,
                   rec: np.ndarray, modified: np.ndarray, io: np.ndarray) -> int:
    """Records + enforcement of one finite chunk (module docstring). Few arguments on purpose: each
    array costs the dispatcher ~0.1 us, so records share one block and scratch is allocated here."""
    rec_i, rec_f = rec, rec.view(np.float64)[:, 5:]
    h, d = raw.shape
    has_a, has_j, mode, round32 = io[0] != 0.0, io[1] != 0.0, int(io[2]), io[3] != 0.0
    stats = io[4:]
    k = hist.shape[0]
    ext = np.empty((k + h, d))
    ext[:k] = hist
    ext[k:] = raw
    marks = np.empty((h, d), dtype=np.uint8)
    n = _detect(ext, k, lim, has_a, has_j, step0, chunk, rec_i, rec_f, marks)
    if n < 0:
        return -1
    out[:, :] = raw
    modified[:] = False
    worst = 0.0
    if n > 0:
        if mode == _CLIP:
            worst = _clip_chunk(raw, hist, ext, lim, has_a, round32, out, marks, modified)
        elif mode == _SCALE:
            bad = np.empty((h, d), dtype=np.bool_)
            worst = _scale_chunk(raw, hist, ext, lim, has_a, round32, out, bad, marks, modified)
    for kind in range(4):  # records per kind (bounds, velocity, acceleration, jerk)
        stats[2 + kind] = 0
    for i in range(n):
        stats[2 + rec_i[i, 4]] += 1
    n_mod = 0
    for t in range(h):
        n_mod += 1 if modified[t] else 0
    stats[0], stats[1] = n_mod, worst
    return n


def warm() -> None:
    """Compile (or load from numba's cache) and run the kernel once on the production signature."""
    raw = np.array([[0.0, 2.0], [0.5, 0.5], [3.0, -1.0]])
    lim = np.array([[-1.0, -1.0], [1.0, 1.0], [0.6, 0.6], [0.5, 0.5], [_INF, _INF],
                    [-1.0, -1.0], [1.0, 1.0], [0.6, 0.6], [0.5, 0.5], [1.0, 1.0], [1.5, 1.5]])
    for mode in sorted(set(MODE_CODES.values())):
        for hist in (np.zeros((0, 2)), np.zeros((3, 2))):
            out = np.empty_like(raw)
            io = np.zeros(10)
            io[:4] = 1, 1, mode, 0
            enforce_kernel(raw, hist, lim, 0, 0, out, np.empty((24, 8), dtype=np.int64), np.empty(3, dtype=np.bool_),
                           io)
