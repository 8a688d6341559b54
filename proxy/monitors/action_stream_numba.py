"""Compiled streaming monitors (numba): every metric of ``StreamingMonitors.update`` in one call.

Imported only through ``safecontract.proxy.jit`` (this module imports numba). Same per-step
definitions as the numpy streaming path (``action_stream.py``) and the offline reference: counts and
comparisons are exact; float sums add in another order (equal to rounding). It computes the
``action_stream`` family only (``COMPUTES``): every other family runs its numpy reference.

One module on purpose: numba's on-disk cache is keyed by the file of the function compiled, so a
kernel must call only kernels of its own file (an edit elsewhere would leave a stale machine code).
For the same reason the accumulator layout (``action_stream.Acc``) never reaches a kernel as a
global (numba would freeze its indices into the cached code, and a layout change in action_stream.py
would not invalidate it): the accumulators arrive as one record (``action_stream.ACC_RECORD``) and are
read by field name, and the record's fields are part of the kernel's signature, which the cache keys on.

Spectral metrics, incrementally (``spectral_stream``): for every new length-W window, the two scores
of ``spectral.spectral_window_scores`` (the literal FFT reference). Sliding DFT: for a window
``x_s .. x_{s+W-1}`` and a frequency ω, ``X_ω(s) = Σ_n (x_{s+n} - r) e^{-iωn}`` slides as
``X_ω(s+1) = e^{iω} (X_ω(s) - (x_s - r)) + (x_{s+W} - r) e^{-iω(W-1)}``: O(1) per window and
frequency, instead of O(W). numpy's (symmetric) Hann window is ``h_n = 1/2 - cos(θn)/2``,
θ = 2π/(W-1), so the Hann-windowed bin k is ``Y_k = X(ω_k)/2 - X(ω_k - θ)/4 - X(ω_k + θ)/4`` (three
sums per needed bin: the c low bins and the Nyquist bin; two at k = 0 and W/2, where the third
is the conjugate of the second). The sums are taken relative to a reference r, moved to every
window's mean (``X(x - r') = X(x - r) - (r' - r)·Σ_n e^{-iωn}``), so they stay at the scale of the
window's own spread and centring cancels nothing. They are kept between chunks and restarted from
the window itself every ``RESTART`` windows, so rounding drift stays that of a few dozen updates
whatever the chunking, and a chunk of K steps costs O(K) however small K is.

Per window and joint: the mean from the k = 0 sum; the total variation as a sliding sum;
``E' = Σ (h (x - mean) - Y^c_0/W)²`` directly (a sum of squares: a still joint gives exactly 0, as the
FFT does), so the corrected total ``Σ_{k≥1} |Y^c_k|² = (W E' + |Y^c_{W/2}|²) / 2`` by Parseval with no
subtraction (no Nyquist term for odd W), with ``Y^c_k = Y_k - (mean - r) H_k`` (``H`` = DFT of the
window; mean - r ~ 0); the paper's ``Σ (h x)² = E_c + 2·mean·B + mean²·Σh²`` (E_c = E' + (Y^c_0)²/W),
``B = Σ h² (x - mean)`` from the sums at 0, θ and 2θ (h² = 3/8 - cos(θn)/2 + cos(2θn)/8).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["RESTART", "monitors_kernel", "spectral_stream", "spectral_tables"]

#: What this module's kernels compute (``safecontract.proxy.jit.computes``).
COMPUTES = {"monitor": ("action_stream",)}
_OPTS = dict(cache=True, nogil=True, error_model="numpy")
_COHERENCE_EPS = 1e-8
_SER_EPS = 1e-10
_STILL_REL = 1e-9
_ENERGY_REL = 1e-18
#: Windows between two restarts of the sliding DFT from the window itself (bounds its rounding drift).
RESTART = 64


@njit(**_OPTS)
def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@njit(**_OPTS)
def monitors_kernel(ext: np.ndarray, m: int, n0: int, cfg_f: np.ndarray, cfg_i: np.ndarray, max_delta: np.ndarray,
                    jerk_lim: np.ndarray, accs: np.ndarray, st: np.ndarray, last_sign: np.ndarray, hann: np.ndarray,
                    fre: np.ndarray, fim: np.ndarray, bins: np.ndarray, dft_h: np.ndarray, sums: np.ndarray,
                    ref: np.ndarray, sstate: np.ndarray) -> None:
    """Add the steps ``ext[m:]`` (K new rows after m remembered ones) to the accumulators in place.

    accs: (1,) ``ACC_RECORD`` array, the accumulators by name; cfg_f = (stall_threshold, reversal_deadband,
    scalar jerk limit); cfg_i = (stall_window, momentum_window, spectral_window, jerk_per_joint);
    st = (stall run,); n0: steps seen before.
    """
    acc = accs[0]
    tau, deadband, jerk_scalar = cfg_f[0], cfg_f[1], cfg_f[2]
    stall_w, w, sw, per_joint = cfg_i[0], cfg_i[1], cfg_i[2], cfg_i[3] != 0
    rows, d = ext.shape
    k = rows - m
    run = st[0]
    for i in range(k):
        e = m + i
        g = n0 + i                                   # global step index of this row
        if g < 1:
            continue
        tv = 0.0
        sq = 0.0
        vel = False
        # The counts are whole numbers (exact in float64, in any order): counted without branches,
        # which the signs of a noisy stream would mispredict, and added once per step.
        n_opp = 0
        n_rev = 0
        n_flip = 0
        for j in range(d):
            dj = ext[e, j] - ext[e - 1, j]
            a = abs(dj)
            tv += a
            sq += dj * dj
            vel = vel or a > max_delta[j]
            sd = _sign(dj)
            s = sd if (deadband == 0.0 or a > deadband) else 0.0
            ls = last_sign[j]
            opp = (s != 0.0) & (ls != 0.0)
            n_opp += opp
            n_rev += opp & (s != ls)
            last_sign[j] = s if s != 0.0 else ls
            if g >= 2:
                n_flip += sd != _sign(ext[e - 1, j] - ext[e - 2, j])
        acc.revf_n += n_opp
        acc.revf += n_rev
        acc.rev += n_flip
        acc.tv += tv
        acc.vel += 1.0 if vel else 0.0
        run = run + 1 if math.sqrt(sq) < tau else 0
        if run >= stall_w:
            acc.stall += 1.0
        if g >= 3:
            jm = 0.0
            jv = False
            for j in range(d):
                d0 = ext[e, j] - ext[e - 1, j]
                d1 = ext[e - 1, j] - ext[e - 2, j]
                d2 = ext[e - 2, j] - ext[e - 3, j]
                j3 = (d0 - d1) - (d1 - d2)
                aj = abs(j3)
                jm = aj if aj > jm else jm
                jv = jv or (per_joint and aj > jerk_lim[j])
            acc.jerk_sum += jm
            acc.jerk_sq += jm * jm
            acc.jerk_viol += 1.0 if (jv if per_joint else jm > jerk_scalar) else 0.0
        if g >= w:
            nm2 = 0.0
            nc2 = 0.0
            dot = 0.0
            for j in range(d):
                mo = (ext[e - 1, j] - ext[e - w, j]) / (w - 1)
                cu = ext[e, j] - ext[e - 1, j]
                nm2 += mo * mo
                nc2 += cu * cu
                dot += mo * cu
            nm, nc = math.sqrt(nm2), math.sqrt(nc2)
            cos = 1.0 if (nm < _COHERENCE_EPS or nc < _COHERENCE_EPS) else dot / (nm * nc)
            if cos < acc.coh_min:
                acc.coh_min = cos
            acc.coh_n += 1.0
    st[0] = run
    cs = k if n0 >= sw - 1 else k - (sw - 1 - n0)   # new windows (the window ending at step g needs g >= W-1)
    if cs > 0:
        spectral_stream(ext, rows - cs - sw + 1, cs, accs, hann, fre, fim, bins, dft_h, sums, ref, sstate)


def spectral_tables(w: int, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Constants of the sliding DFT for window W and c low bins.

    Returns ``hann`` (W,) (np.hanning); ``fre``/``fim`` (F, W + 3): real and imaginary parts of
    [e^{-iωn} for n < W, e^{iω}, e^{-iω(W-1)}, G = Σ_n e^{-iωn}] per kept frequency (the bins'
    frequencies, then 2θ);
    ``bins`` int64 (n_bins, 3) = indices of ω_k, ω_k - θ, ω_k + θ (-1: the conjugate of ω_k - θ),
    Nyquist last; ``dft_h`` complex (n_bins,): the window's own DFT at those bins.
    """
    hann = np.hanning(w)
    ks = list(range(c)) + ([w // 2] if w % 2 == 0 else [])
    theta = 2.0 * np.pi / (w - 1)
    n = np.arange(w)
    omegas: list[float] = []
    bins = []
    for k in ks:
        om = 2.0 * np.pi * k / w
        edge = k == 0 or 2 * k == w
        bins.append([len(omegas), len(omegas) + 1, -1 if edge else len(omegas) + 2])
        omegas += [om, om - theta] + ([] if edge else [om + theta])
    omegas.append(2.0 * theta)
    om = np.asarray(omegas)[:, None]
    table = np.hstack((np.exp(-1j * om * n), np.exp(1j * om), np.exp(-1j * om * (w - 1)),
                       np.exp(-1j * om * n).sum(axis=1, keepdims=True)))
    dft_h = np.array([np.sum(hann * np.exp(-2j * np.pi * k * n / w)) for k in ks], dtype=np.complex128)
    return (hann, np.ascontiguousarray(table.real), np.ascontiguousarray(table.imag),
            np.array(bins, dtype=np.int64), dft_h)


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def spectral_stream(ext: np.ndarray, s0: int, cs: int, accs: np.ndarray, hann: np.ndarray, fre: np.ndarray,
                    fim: np.ndarray, bins: np.ndarray, dft_h: np.ndarray, sums: np.ndarray, ref: np.ndarray,
                    state: np.ndarray) -> None:
    """Scores of the ``cs`` windows starting at ext rows s0 .. s0+cs-1, summed into the accumulators
    ``ser_sum``, ``hf_sum`` and ``ser_n`` of ``accs[0]``; ``ext`` holds the row s0 - 1 too when s0 >= 1.

    State, updated in place: ``sums`` (2, F, dp) re/im sliding sums (dp = D padded to a multiple
    of 8: the inner loops run over it, contiguous and branch-free, so the compiler vectorises them);
    ``ref`` (2, dp) = the reference r and the window's total variation; ``state`` int64 = (slides
    since the last restart, 1 if the sums describe the window starting at row s0 - 1 else 0).
    """
    acc = accs[0]
    w = hann.shape[0]
    d = ext.shape[1]
    dp = sums.shape[2]
    n_f = fre.shape[0]
    n_bins = bins.shape[0]
    has_nyq = w % 2 == 0
    n_low = n_bins - 1 if has_nyq else n_bins        # the Nyquist bin, when there is one, is last
    f2t = n_f - 1                                    # the sum at 2θ
    h_sq = 0.0
    for n in range(w):
        h_sq += hann[n] * hann[n]
    sr, si = sums[0], sums[1]
    rb, tvs = ref[0], ref[1]
    # per window and joint, from the sliding sums: low-bin energies, the edge-bin terms of both
    # Parseval totals, the mean, B and the total variation
    lp = np.empty((cs, dp))
    lc = np.empty((cs, dp))
    tp = np.empty((cs, dp))
    tc = np.empty((cs, dp))
    y0 = np.empty((cs, dp))
    m_abs = np.empty((cs, dp))
    m_ref = np.empty((cs, dp))            # the reference r of each window, and its mean - r
    m_rel = np.empty((cs, dp))
    bh = np.empty((cs, dp))
    tv = np.empty((cs, dp))
    yr = np.zeros(dp)                    # padded joints stay 0 throughout
    yi = np.zeros(dp)
    mr = np.zeros(dp)
    count, valid = state[0], state[1]
    for t in range(cs):
        s = s0 + t
        if valid == 0 or count >= RESTART:   # from the window itself, relative to its first sample
            for j in range(d):
                rb[j] = ext[s, j]
            sr[:, :] = 0.0
            si[:, :] = 0.0
            tvs[:] = 0.0
            for n in range(w):
                for j in range(d):
                    if n >= 1:
                        tvs[j] += abs(ext[s + n, j] - ext[s + n - 1, j])
                    mr[j] = ext[s + n, j] - rb[j]
                for f in range(n_f):
                    cr, ci = fre[f, n], fim[f, n]
                    for j in range(dp):
                        sr[f, j] += mr[j] * cr
                        si[f, j] += mr[j] * ci
            count, valid = 0, 1
        else:                                # X(s+1) = e^{iω} (X(s) - x_s) + x_{s+W} e^{-iω(W-1)}
            for j in range(d):
                tvs[j] += abs(ext[s + w - 1, j] - ext[s + w - 2, j]) - abs(ext[s, j] - ext[s - 1, j])
                yr[j] = ext[s - 1, j] - rb[j]    # leaving
                yi[j] = ext[s + w - 1, j] - rb[j]  # entering
            for f in range(n_f):
                cr, ci, gr, gi = fre[f, w], fim[f, w], fre[f, w + 1], fim[f, w + 1]
                for j in range(dp):
                    a = sr[f, j] - yr[j]
                    b = si[f, j]
                    sr[f, j] = cr * a - ci * b + yi[j] * gr
                    si[f, j] = ci * a + cr * b + yi[j] * gi
            count += 1
        # re-reference to the window's mean: X(x - r') = X(x - r) - (r' - r) G, so the sums stay at the
        # scale of the window's own spread (no cancellation when the centred spectrum is small)
        for j in range(dp):
            r_new = rb[j] + sr[0, j] / w
            mr[j] = r_new - rb[j]                 # the change actually made (exact): the sums follow it
            rb[j] = r_new
        for f in range(n_f):
            g_r, g_i = fre[f, w + 2], fim[f, w + 2]
            for j in range(dp):
                sr[f, j] -= mr[j] * g_r
                si[f, j] -= mr[j] * g_i
        for j in range(dp):
            mr[j] = sr[0, j] / w                  # window mean - r: ~0 after re-referencing
            m_abs[t, j] = mr[j] + rb[j]
            m_ref[t, j] = rb[j]
            m_rel[t, j] = mr[j]
            tv[t, j] = tvs[j]
            # Σ h² (x - mean) = 3/8 X(0) - Re X(θ)/2 + Re X(2θ)/8 (relative to r; X(θ) = conj X(-θ)) - (mean - r) Σh²
            bh[t, j] = 0.375 * sr[0, j] - 0.5 * sr[1, j] + 0.125 * sr[f2t, j] - mr[j] * h_sq
        for b in range(n_bins):
            f0, f1, f2 = bins[b, 0], bins[b, 1], bins[b, 2]
            if f2 >= 0:                          # Y_k (of x - r) = X(ω_k)/2 - X(ω_k - θ)/4 - X(ω_k + θ)/4
                for j in range(dp):
                    yr[j] = 0.5 * sr[f0, j] - 0.25 * sr[f1, j] - 0.25 * sr[f2, j]
                    yi[j] = 0.5 * si[f0, j] - 0.25 * si[f1, j] - 0.25 * si[f2, j]
            else:                                # X(ω_k + θ) = conj X(ω_k - θ) at k = 0 and W/2
                for j in range(dp):
                    yr[j] = 0.5 * sr[f0, j] - 0.5 * sr[f1, j]
                    yi[j] = 0.5 * si[f0, j]
            hr, hi = dft_h[b].real, dft_h[b].imag
            for j in range(dp):
                pr = yr[j] + rb[j] * hr          # Y_k of x (paper)
                pi_ = yi[j] + rb[j] * hi
                cr_ = yr[j] - mr[j] * hr         # Y_k of x - mean (corrected)
                ci_ = yi[j] - mr[j] * hi
                ep = pr * pr + pi_ * pi_
                enc = cr_ * cr_ + ci_ * ci_
                if b == 0:
                    lp[t, j] = ep
                    lc[t, j] = 0.0
                    tp[t, j] = ep                # + W Σ(hx)² below (+ E_{W/2})
                    tc[t, j] = 0.0               # W Σ(h(x - mean) - Y^c_0/W)² below (+ |Y^c_{W/2}|²)
                    y0[t, j] = cr_               # Y^c_0 (real)
                elif b < n_low:
                    lp[t, j] += ep
                    lc[t, j] += enc
                else:
                    tp[t, j] += ep
                    tc[t, j] += enc
    state[0], state[1] = count, valid
    # E' = Σ (h (x - mean) - Y^c_0 / W)², directly, per joint over all windows at once: a sum of squares
    # (a still joint gives exactly 0, as the FFT does) whose W-fold is Σ_{all k} |Y^c_k|² - |Y^c_0|², so
    # the corrected total needs no subtraction (an error ε in Y^c_0 costs only ε²/W).
    # x - mean as (x - r) - (mean - r): x - r is exact for x near r (Sterbenz), and mean - r is small, so
    # this is far more precise than x - mean in absolute units (whose rounding is ulp(|x|)).
    ec = np.zeros((d, cs))
    xj = np.empty(cs + w - 1)
    rj = np.empty(cs)
    mj = np.empty(cs)
    cj = np.empty(cs)
    for j in range(d):
        for q in range(cs + w - 1):
            xj[q] = ext[s0 + q, j]
        for t in range(cs):
            rj[t] = m_ref[t, j]
            mj[t] = m_rel[t, j]
            cj[t] = y0[t, j] / w
        for n in range(w):
            hn = hann[n]
            for t in range(cs):
                z = hn * ((xj[t + n] - rj[t]) - mj[t]) - cj[t]
                ec[j, t] += z * z
    for t in range(cs):
        low_p = 0.0
        tot_p = 0.0
        frac = 0.0
        n_mov = 0
        for j in range(d):
            ma = m_abs[t, j]
            e_c = ec[j, t] + y0[t, j] * y0[t, j] / w                   # Σ (h (x - mean))²
            e_p = e_c + 2.0 * ma * bh[t, j] + ma * ma * h_sq           # Σ (h x)²
            low_p += lp[t, j]
            tot_p += (w * e_p + tp[t, j]) / 2.0                        # Parseval, one-sided
            total_c = (w * ec[j, t] + tc[t, j]) / 2.0                  # Σ_{k>=1} |Y^c_k|²
            tvj = tv[t, j]
            if tvj > _STILL_REL * max(1.0, abs(ma)) and total_c > _ENERGY_REL * tvj * tvj:
                frac += (total_c - lc[t, j]) / total_c
                n_mov += 1
        acc.ser_sum += low_p / (tot_p + _SER_EPS)
        acc.hf_sum += frac / n_mov if n_mov > 0 else 0.0
        acc.ser_n += 1.0


def warm() -> None:
    """Compile (or load from numba's cache) and run the kernel once on the production signature."""
    from safecontract.proxy.monitors.action_stream import ACC_RECORD, _new_accumulators

    tables = spectral_tables(8, 2)
    ext = np.cumsum(np.ones((12, 2)), axis=0)
    acc = _new_accumulators().view(ACC_RECORD)
    sums, ref, sstate = np.zeros((2, tables[1].shape[0], 8)), np.zeros((2, 8)), np.zeros(2, dtype=np.int64)
    for lo, hi, m, n0 in ((0, 9, 0, 0), (1, 12, 8, 9)):  # a first chunk, then one that slides on from it
        monitors_kernel(ext[lo:hi].copy(), m, n0, np.array([1.0, 0.0, 100.0]),
                        np.array([10, 5, 8, 0], dtype=np.int64), np.ones(2), np.ones(2), acc,
                        np.zeros(1, dtype=np.int64), np.zeros(2), *tables, sums, ref, sstate)
