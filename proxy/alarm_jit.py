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
of their table in ``tab``); ``tab`` holds per scorer the (len + 1,) -log p table (position: the p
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


@njit(**_OPTS)
def _rank(cal: np.ndarray, lo: int, n: int, s: float) -> int:
    """#{cal[lo:lo+n] < s} (np.searchsorted(..., side="left"))."""
    a, b = 0, n
    while a < b:
        mid = (a + b) >> 1
        if cal[lo + mid] < s:
            a = mid + 1
        else:
            b = mid
    return a


@njit(**_OPTS)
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
                   tab: np.ndarray, sf: np.ndarray, si: np.ndarray, out_p: np.ndarray, out_steps: np.ndarray,
                   out_soft: np.ndarray) -> int:
    rows, d = ext.shape
    k = rows - m
    tau, drift, hard_ev, thr, alpha = pf[0], pf[1], pf[2], pf[3], pf[4]
    w_pos, w_vel, w_acc, w_stall = pf[5], pf[6], pf[7], pf[8]
    has_pos, has_hard, has_episode, has_soft = pi[0] != 0, pi[1] != 0, pi[2] != 0, pi[3] != 0
    p_off, p_len, p_n, p_tab = pi[10], pi[11], pi[12], pi[13]
    v_off, v_len, v_tab = pi[14], pi[15], pi[17]
    a_off, a_len, a_tab = pi[18], pi[19], pi[21]
    s_off, s_len, s_tab = pi[22], pi[23], pi[25]
    out_soft[:] = 0
    n_ep0, n_llr0, n_pap0 = si[1], si[4], si[7]
    # alarm-step slots count from 0 within this call
    si[1], si[4], si[7] = 0, 0, 0
    s, mx = sf[0], sf[1]
    run = si[0]
    fired = 0
    for i in range(k):
        e = m + i
        # position score and p-value (also the soft scorer's: the same scorer)
        pos_nl = 0.0
        if has_pos:
            sc = 0.0
            for j in range(d):
                z = abs(ext[e, j] - vecs[0, j]) / vecs[1, j]
                sc = z if z > sc else sc
            r = _rank(cal, p_off, p_len, sc)
            out_p[i] = tab[p_tab + r]
            pos_nl = tab[p_tab + p_len + 1 + r]
            if _cusum_int(out_p[i] < alpha, si, 3, pi[4], pi[5], pi[6], out_steps, 1, i):
                fired |= 2
            if _cusum_int(out_p[i] < alpha, si, 6, pi[7], pi[8], pi[9], out_steps, 2, i):
                fired |= 4
        vel = 0.0
        acc = 0.0
        bad = False
        soft_b = soft_v = soft_a = False
        sq = 0.0
        for j in range(d):
            x = ext[e, j]
            bad = bad or x < vecs[4, j] or x > vecs[5, j]
            soft_b = soft_b or x < vecs[8, j] or x > vecs[9, j]
            if e >= 1:
                d1 = x - ext[e - 1, j]
                sq += d1 * d1
                z = abs(d1) / vecs[2, j]
                vel = z if z > vel else vel
                bad = bad or abs(d1) > vecs[6, j]
                soft_v = soft_v or abs(d1) > vecs[10, j]
                if e >= 2:
                    d2 = d1 - (ext[e - 1, j] - ext[e - 2, j])
                    z = abs(d2) / vecs[3, j]
                    acc = z if z > acc else acc
                    bad = bad or abs(d2) > vecs[7, j]
                    soft_a = soft_a or abs(d2) > vecs[11, j]
        if has_soft:
            out_soft[0] += 1 if soft_b else 0
            out_soft[1] += 1 if soft_v else 0
            out_soft[2] += 1 if soft_a else 0
        if not has_episode:
            continue
        if e >= 1:
            run = run + 1 if math.sqrt(sq) < tau else 0
        ev = 0.0
        if w_pos != 0.0 and has_pos:
            ev += w_pos * pos_nl
        if w_vel != 0.0:
            ev += w_vel * tab[v_tab + _rank(cal, v_off, v_len, vel)]
        if w_acc != 0.0:
            ev += w_acc * tab[a_tab + _rank(cal, a_off, a_len, acc)]
        if w_stall != 0.0:
            ev += w_stall * tab[s_tab + _rank(cal, s_off, s_len, float(run) if e >= 1 else 0.0)]
        if hard_ev != 0.0 and has_hard:
            ev += hard_ev * (1.0 if bad else 0.0)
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
    pi = np.array([1, 1, 1, 1, 3, 20, 60, 19, 1, 61, 0, 3, 3, 0, 3, 2, 2, 8, 5, 2, 2, 11, 7, 2, 2, 14],
                  dtype=np.int64)
    ext = np.cumsum(np.full((5, d), 0.1), axis=0)
    observe_kernel(ext, 0, vecs, np.array([0.05, 0.1, 1.0, 3.0, 0.05, 0.25, 1.0, 1.0, 1.0]), pi, cal, tab,
                   np.zeros(2), np.zeros(9, dtype=np.int64), np.empty(5), np.empty((3, 5), dtype=np.int64),
                   np.zeros(3, dtype=np.int64))
