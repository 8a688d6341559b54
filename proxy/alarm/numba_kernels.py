"""Compiled observe step (numba): p-values, soft-tier counts and the three alarm statistics in one call.

Imported only through ``safecontract.proxy.jit`` (this module imports numba); fed and read back by
``guard_kernels.CompiledObserver``. A port of the numpy references, with results equal to them
exactly (``tests/test_kernels.py``): ``ConformalScorer.p_values`` (a p-value is a table lookup at
the searchsorted rank, the table computed by the same numpy expression), ``SoftTier.exceedances``,
``alarm.EpisodeAlarm.update`` (evidence = Σ_f w_f·(-log p_f) + H·hard in the same order, ``-log p``
from a table computed by numpy's log), and ``detect._IntegerCUSUM.update`` for the LLR and the
paper CUSUM on ``p < alpha``.

Arguments: ``ext`` (m + K, D) = the last m <= 2 raw executed steps, then the K new ones; ``vecs``
(12, D) rows = position mu, sigma, velocity scale, acceleration scale, hard lower, upper,
max_delta, max_accel, soft lower, upper, max_delta, max_accel (inf = no limit); ``pf`` = (stall τ,
drift, hard evidence H, threshold (inf = never), alpha, w_position, w_velocity, w_acceleration,
w_stall); ``pi`` = (has position scorer, has hard term, has episode alarm, has soft tier,
llr up, down, alarm units, paper up, down, alarm units, then for position / velocity /
acceleration / stall scorers: offset and length of their sorted scores in ``cal``, n_cal, offset
of their table in ``tab``; then per scorer the offset and count of its ``buckets`` (see ``_rank``),
whose step and 1/step follow the weights in ``pf``); ``tab`` holds per scorer the (len + 1,)
-log p table (position: the p
table, then the -log p table); state ``sf`` = (S, max S) and ``si`` = (stall run, alarms, steps;
llr S, alarms, steps; paper S, alarms, steps) updated in place; outputs ``out_p`` (K,) position
p-values, ``out_steps`` (3, K) alarm steps of the episode / llr / paper statistic (their counts are
the increases of si[1], si[4], si[7]), ``out_soft`` (3,) soft bounds / velocity / acceleration
counts. Returns a bit mask: 1 episode alarm fired, 2 llr, 4 paper.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["observe_kernel"]

_OPTS = dict(cache=True, nogil=True, error_model="numpy")
# Helpers that take arrays are inlined: a call would pay two atomic reference-count updates per array.
_INLINE = dict(_OPTS, inline="always")


@njit(**_INLINE)
def _rank(cal: np.ndarray, lo: int, n: int, s: float, buckets: np.ndarray, b_off: int, n_b: int, step: float,
          inv: float) -> int:
    """#{cal[lo:lo+n] < s} (np.searchsorted(..., side="left")), exactly.

    ``buckets[b_off + b]`` = #{cal < b·step} for b = 0..n_b (the same float products as here), so the
    rank lies between two bucket counts; the few scores between them are searched. (A plain binary
    search over thousands of scores mispredicts a branch per level: most of the kernel's time.)
    """
    if n == 0:
        return 0
    if s > cal[lo + n - 1]:
        return n
    b = int(s * inv) if s * inv < n_b else n_b
    while b > 0 and s < b * step:
        b -= 1
    while b < n_b and s >= (b + 1) * step:
        b += 1
    a = buckets[b_off + b]
    e = buckets[b_off + b + 1] if b < n_b else n
    while e - a > 8:
        mid = (a + e) >> 1
        if cal[lo + mid] < s:
            a = mid + 1
        else:
            e = mid
    while a < e and cal[lo + a] < s:
        a += 1
    return a


@njit(**_INLINE)
def _cusum_int(x: bool, si: np.ndarray, base: int, up: int, down: int, h: int, out_steps: np.ndarray, row: int,
               i: int) -> bool:
    s = si[base]
    s = s + up if x else (s - down if s > down else 0)
    fired = False
    if s >= h:
        s = 0
        fired = True
        out_steps[row, si[base + 1]] = si[base + 2] + i  # slot = alarms so far in this call (reset below)
        si[base + 1] += 1
    si[base] = s
    return fired


@njit(**_OPTS)
def observe_kernel(ext: np.ndarray, m: int, vecs: np.ndarray, pf: np.ndarray, pi: np.ndarray, cal: np.ndarray,
                   tab: np.ndarray, buckets: np.ndarray, sf: np.ndarray, si: np.ndarray, out_p: np.ndarray,
                   out_steps: np.ndarray, out_soft: np.ndarray) -> int:
    rows, d = ext.shape
    k = rows - m
    tau, drift, hard_ev, thr, alpha = pf[0], pf[1], pf[2], pf[3], pf[4]
    w_pos, w_vel, w_acc, w_stall = pf[5], pf[6], pf[7], pf[8]
    has_pos, has_hard, has_episode, has_soft = pi[0] != 0, pi[1] != 0, pi[2] != 0, pi[3] != 0
    p_off, p_len, p_tab = pi[10], pi[11], pi[13]
    v_off, v_len, v_tab = pi[14], pi[15], pi[17]
    a_off, a_len, a_tab = pi[18], pi[19], pi[21]
    s_off, s_len, s_tab = pi[22], pi[23], pi[25]
    # bucket index per scorer (position, velocity, acceleration, stall): offset, count; step, 1/step
    pb, pnb, pst, pin = pi[26], pi[27], pf[9], pf[10]
    vb, vnb, vst, vin = pi[28], pi[29], pf[11], pf[12]
    ab, anb, ast, ain = pi[30], pi[31], pf[13], pf[14]
    sb, snb, sst, sin = pi[32], pi[33], pf[15], pf[16]
    out_soft[:] = 0
    n_ep0, n_llr0, n_pap0 = si[1], si[4], si[7]
    # alarm-step slots count from 0 within this call
    si[1], si[4], si[7] = 0, 0, 0
    # Features of every new step, vectorised over the steps (joint-outer loops on a transposed copy);
    # a max over joints of non-negative scores does not depend on the order it is taken in.
    xt = np.empty((d, rows))
    for e in range(rows):
        for j in range(d):
            xt[j, e] = ext[e, j]
    pos = np.zeros(k)
    vel = np.zeros(k)
    acc_s = np.zeros(k)
    sq = np.zeros(k)
    bad = np.zeros(k, dtype=np.bool_)
    s_b = np.zeros(k, dtype=np.bool_)
    s_v = np.zeros(k, dtype=np.bool_)
    s_a = np.zeros(k, dtype=np.bool_)
    i1, i2 = max(0, 1 - m), max(0, 2 - m)   # the first new steps with one / two predecessors
    for j in range(d):
        mu, sg, lo_h, hi_h, lo_s, hi_s = vecs[0, j], vecs[1, j], vecs[4, j], vecs[5, j], vecs[8, j], vecs[9, j]
        xj = xt[j]
        for i in range(k):
            x = xj[m + i]
            z = abs(x - mu) / sg
            pos[i] = z if z > pos[i] else pos[i]
            bad[i] |= (x < lo_h) | (x > hi_h)
            s_b[i] |= (x < lo_s) | (x > hi_s)
        sv_j, vh, vs = vecs[2, j], vecs[6, j], vecs[10, j]
        for i in range(i1, k):
            d1 = xj[m + i] - xj[m + i - 1]
            sq[i] += d1 * d1
            z = abs(d1) / sv_j
            vel[i] = z if z > vel[i] else vel[i]
            bad[i] |= abs(d1) > vh
            s_v[i] |= abs(d1) > vs
        sa_j, ah, as_ = vecs[3, j], vecs[7, j], vecs[11, j]
        for i in range(i2, k):
            d2 = (xj[m + i] - xj[m + i - 1]) - (xj[m + i - 1] - xj[m + i - 2])
            z = abs(d2) / sa_j
            acc_s[i] = z if z > acc_s[i] else acc_s[i]
            bad[i] |= abs(d2) > ah
            s_a[i] |= abs(d2) > as_
    if has_soft:
        for i in range(k):
            out_soft[0] += 1 if s_b[i] else 0
            out_soft[1] += 1 if s_v[i] else 0
            out_soft[2] += 1 if s_a[i] else 0
    # The sequential part: ranks, the integer CUSUMs, the stall run and the evidence CUSUM.
    s, mx = sf[0], sf[1]
    run = si[0]
    fired = 0
    for i in range(k):
        e = m + i
        pos_nl = 0.0
        if has_pos:  # the position p-value (the soft scorer's: the same scorer)
            r = _rank(cal, p_off, p_len, pos[i], buckets, pb, pnb, pst, pin)
            out_p[i] = tab[p_tab + r]
            pos_nl = tab[p_tab + p_len + 1 + r]
            if _cusum_int(out_p[i] < alpha, si, 3, pi[4], pi[5], pi[6], out_steps, 1, i):
                fired |= 2
            if _cusum_int(out_p[i] < alpha, si, 6, pi[7], pi[8], pi[9], out_steps, 2, i):
                fired |= 4
        sq_i = sq[i]
        vel_i, acc_i, bad_i = vel[i], acc_s[i], bad[i]
        if not has_episode:
            continue
        if e >= 1:
            run = run + 1 if math.sqrt(sq_i) < tau else 0
        ev = 0.0
        if w_pos != 0.0 and has_pos:
            ev += w_pos * pos_nl
        if w_vel != 0.0:
            ev += w_vel * tab[v_tab + _rank(cal, v_off, v_len, vel_i, buckets, vb, vnb, vst, vin)]
        if w_acc != 0.0:
            ev += w_acc * tab[a_tab + _rank(cal, a_off, a_len, acc_i, buckets, ab, anb, ast, ain)]
        if w_stall != 0.0:
            ev += w_stall * tab[s_tab + _rank(cal, s_off, s_len, float(run) if e >= 1 else 0.0, buckets, sb, snb, sst,
                                              sin)]
        if hard_ev != 0.0 and has_hard:
            ev += hard_ev * (1.0 if bad_i else 0.0)
        x_ev = ev - drift
        s = s + x_ev if s + x_ev > 0.0 else 0.0
        if s > mx:
            mx = s
        if s > thr:
            fired |= 1
            out_steps[0, si[1]] = si[2] + i
            si[1] += 1
            s = 0.0
    sf[0], sf[1] = s, mx
    si[0] = run
    # back to totals: alarms counted in this call were slot counters
    n_ep, n_llr, n_pap = si[1], si[4], si[7]
    si[1], si[4], si[7] = n_ep0 + n_ep, n_llr0 + n_llr, n_pap0 + n_pap
    si[2] += k
    si[5] += k if has_pos else 0
    si[8] += k if has_pos else 0
    return fired


def warm() -> None:
    """Compile (or load from numba's cache) and run the kernel once on the production signature."""
    d = 2
    vecs = np.ones((12, d))
    vecs[[4, 8]] = -1.0
    cal = np.array([0.5, 1.0, 2.0, 0.5, 1.0, 0.5, 1.0, 1.0, 2.0])
    tab = np.linspace(1.0, 0.1, 4 + 4 + 3 + 3 + 4)
    pi = np.array([1, 1, 1, 1, 3, 20, 60, 19, 1, 61, 0, 3, 3, 0, 3, 2, 2, 8, 5, 2, 2, 11, 7, 2, 2, 14,
                   0, 2, 3, 2, 6, 2, 9, 2], dtype=np.int64)
    buckets = np.array([0, 1, 3, 0, 1, 2, 0, 1, 2, 0, 0, 2])
    ext = np.cumsum(np.full((5, d), 0.1), axis=0)
    pf = np.array([0.05, 0.1, 1.0, 3.0, 0.05, 0.25, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 2.0, 0.5, 2.0, 1.0, 1.0])
    observe_kernel(ext, 0, vecs, pf, pi, cal, tab, buckets, np.zeros(2), np.zeros(9, dtype=np.int64), np.empty(5),
                   np.empty((3, 5), dtype=np.int64), np.zeros(3, dtype=np.int64))
