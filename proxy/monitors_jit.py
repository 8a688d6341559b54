"""Compiled streaming monitors (numba): every metric of ``StreamingMonitors.update`` in one call.

Imported only through ``safecontract.proxy.jit`` (this module imports numba). Same per-step
definitions as the numpy streaming path (``monitors.py``) and the offline reference: counts and
comparisons are exact; float sums add in another order (equal to rounding).

Spectral metrics, incrementally: a sliding DFT. For a window ``x_s .. x_{s+W-1}`` and frequency ω,
``X_ω(s) = Σ_n x_{s+n} e^{-iωn}`` slides as ``X_ω(s+1) = e^{iω} (X_ω(s) - x_s) + x_{s+W} e^{-iω(W-1)}``:
O(1) per window and frequency instead of O(W). numpy's (symmetric) Hann window is
``h_n = 1/2 - cos(θn)/2``, θ = 2π/(W-1), so the Hann-windowed bin k is
``Y_k = X(ω_k)/2 - X(ω_k - θ)/4 - X(ω_k + θ)/4`` (three sliding sums per needed bin: the c low bins
and the Nyquist bin). Sums are restarted from the window itself every ``_RESTART`` windows, so
rounding drift stays that of a few dozen updates whatever the chunking. The signal is taken
relative to the block's first row (a shift does not change the centred spectrum), which keeps the
centring's cancellation at the scale of the block's displacement. Per window and joint:
mean and total variation from prefix sums; ``E_c = Σ (h (x - mean))²`` and ``B = Σ h² (x - mean)``
directly (sums of squares: a still joint gives exactly 0, as the FFT does); the corrected total
``Σ_{k≥1} |Y^c_k|²`` from Parseval, ``(W E_c - |Y^c_0|² + |Y^c_{W/2}|²) / 2`` (no Nyquist term for
odd W; by Cauchy-Schwarz it loses at most ~log10(W/2) digits), with ``Y^c_k = Y_k - mean·H_k``
(``H`` = DFT of the window); the paper's ``Σ (h x)² = E_c + 2·mean·B + mean²·Σh²``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["ACC_INDEX", "monitors_kernel", "spectral_tables"]

_OPTS = dict(cache=True, nogil=True, error_model="numpy")
#: Accumulator slots (monitors._ACC_NAMES order).
ACC_INDEX = {name: i for i, name in enumerate(("rev", "jerk_sum", "jerk_sq", "jerk_viol", "coh_min", "coh_n",
                                                "ser_sum", "hf_sum", "ser_n", "tv", "vel", "stall", "revf",
                                                "revf_n"))}
_COHERENCE_EPS = 1e-8
_SER_EPS = 1e-10
_STILL_REL = 1e-9
_ENERGY_REL = 1e-18
_RESTART = 64


def spectral_tables(w: int, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constants of the sliding DFT for window W and c low bins.

    Returns ``hann`` (W,) (np.hanning), ``freq`` complex (3, n_bins, W + 2): per needed bin (0..c-1,
    then Nyquist for even W) and per frequency ω_k, ω_k - θ, ω_k + θ: [e^{-iωn} for n < W,
    e^{iω}, e^{-iω(W-1)}], and ``dft_h`` complex (n_bins,): the window's own DFT at those bins.
    """
    hann = np.hanning(w)
    bins = list(range(c)) + ([w // 2] if w % 2 == 0 else [])
    theta = 2.0 * np.pi / (w - 1)
    n = np.arange(w)
    freq = np.empty((3, len(bins), w + 2), dtype=np.complex128)
    for b, k in enumerate(bins):
        for s, om in enumerate((2.0 * np.pi * k / w, 2.0 * np.pi * k / w - theta, 2.0 * np.pi * k / w + theta)):
            freq[s, b, :w] = np.exp(-1j * om * n)
            freq[s, b, w] = np.exp(1j * om)
            freq[s, b, w + 1] = np.exp(-1j * om * (w - 1))
    dft_h = np.array([np.sum(hann * np.exp(-2j * np.pi * k * n / w)) for k in bins], dtype=np.complex128)
    return hann, freq, dft_h


@njit(**_OPTS)
def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@njit(**_OPTS)
def monitors_kernel(ext: np.ndarray, m: int, n0: int, cfg_f: np.ndarray, cfg_i: np.ndarray, max_delta: np.ndarray,
                    jerk_lim: np.ndarray, acc: np.ndarray, st: np.ndarray, last_sign: np.ndarray, hann: np.ndarray,
                    freq: np.ndarray, dft_h: np.ndarray) -> None:
    """Add the steps ``ext[m:]`` (K new rows after m remembered ones) to the accumulators in place.

    cfg_f = (stall_threshold, reversal_deadband, scalar jerk limit); cfg_i = (stall_window,
    momentum_window, spectral_window, jerk_per_joint); st = (stall run,); n0: steps seen before.
    """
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
        for j in range(d):
            dj = ext[e, j] - ext[e - 1, j]
            a = abs(dj)
            tv += a
            sq += dj * dj
            vel = vel or a > max_delta[j]
            s = _sign(dj) if (deadband == 0.0 or a > deadband) else 0.0
            if s != 0.0:
                if last_sign[j] != 0.0:
                    acc[13] += 1.0
                    if s != last_sign[j]:
                        acc[12] += 1.0
                last_sign[j] = s
            if g >= 2 and _sign(dj) != _sign(ext[e - 1, j] - ext[e - 2, j]):
                acc[0] += 1.0
        acc[9] += tv
        acc[10] += 1.0 if vel else 0.0
        run = run + 1 if math.sqrt(sq) < tau else 0
        if run >= stall_w:
            acc[11] += 1.0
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
            acc[1] += jm
            acc[2] += jm * jm
            acc[3] += 1.0 if (jv if per_joint else jm > jerk_scalar) else 0.0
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
            if cos < acc[4]:
                acc[4] = cos
            acc[5] += 1.0
    st[0] = run
    cs = k if n0 >= sw - 1 else k - (sw - 1 - n0)   # new windows (the window ending at step g needs g >= W-1)
    if cs > 0:
        _spectral(ext, rows - cs - sw + 1, cs, sw, acc, hann, freq, dft_h)


@njit(**_OPTS)
def _spectral(ext: np.ndarray, s0: int, cs: int, w: int, acc: np.ndarray, hann: np.ndarray, freq: np.ndarray,
              dft_h: np.ndarray) -> None:
    """Both spectral scores of the ``cs`` windows starting at ext rows s0 .. s0+cs-1, summed into acc.

    Inner loops run over joints or windows (contiguous, no branches), so the compiler vectorises them.
    """
    d = ext.shape[1]
    nb = cs + w - 1
    n_bins = dft_h.shape[0]
    n_f = 3 * n_bins
    has_nyq = w % 2 == 0
    n_low = n_bins - 1 if has_nyq else n_bins        # the Nyquist bin, when there is one, is last
    h_sq = 0.0
    for n in range(w):
        h_sq += hann[n] * hann[n]
    ref = ext[s0].copy()
    x = np.empty((nb, d))
    xt = np.empty((d, nb))
    for q in range(nb):
        for j in range(d):
            v = ext[s0 + q, j] - ref[j]
            x[q, j] = v
            xt[j, q] = v
    # window means and total variations: differences of running sums over the block
    mean = np.empty((d, cs))
    tvw = np.empty((d, cs))
    for j in range(d):
        cx = 0.0
        ctv = 0.0
        for q in range(w):
            cx += xt[j, q]
            if q >= 1:
                ctv += abs(ext[s0 + q, j] - ext[s0 + q - 1, j])
        pre_x = 0.0
        pre_tv = 0.0
        mean[j, 0], tvw[j, 0] = cx / w, ctv
        for t in range(1, cs):
            pre_x += xt[j, t - 1]
            cx += xt[j, t + w - 1]
            pre_tv += abs(ext[s0 + t, j] - ext[s0 + t - 1, j])
            ctv += abs(ext[s0 + t + w - 1, j] - ext[s0 + t + w - 2, j])
            mean[j, t] = (cx - pre_x) / w
            tvw[j, t] = ctv - pre_tv
    # E_c = Σ (h (x - mean))² and B = Σ h² (x - mean) directly (a still joint gives exactly 0), per joint
    # over all windows at once
    ec = np.zeros((d, cs))
    bw = np.zeros((d, cs))
    for j in range(d):
        for n in range(w):
            hn = hann[n]
            for t in range(cs):
                hu = hn * (xt[j, t + n] - mean[j, t])
                ec[j, t] += hu * hu
                bw[j, t] += hn * hu
    fre = np.empty((n_f, w + 2))
    fim = np.empty((n_f, w + 2))
    for f in range(n_f):
        for n in range(w + 2):
            fre[f, n] = freq[f % 3, f // 3, n].real
            fim[f, n] = freq[f % 3, f // 3, n].imag
    sr = np.zeros((n_f, d))
    si = np.zeros((n_f, d))
    lc = np.empty(d)
    lp = np.empty(d)
    tot_p = np.empty(d)
    tot_c = np.empty(d)
    mt = np.empty(d)
    for t in range(cs):
        if t % _RESTART == 0:     # sliding sums from the window itself
            for f in range(n_f):
                for j in range(d):
                    sr[f, j] = 0.0
                    si[f, j] = 0.0
                for n in range(w):
                    cr, ci = fre[f, n], fim[f, n]
                    for j in range(d):
                        sr[f, j] += x[t + n, j] * cr
                        si[f, j] += x[t + n, j] * ci
        else:                     # X(s+1) = e^{iω} (X(s) - x_s) + x_{s+W} e^{-iω(W-1)}
            for f in range(n_f):
                cr, ci, gr, gi = fre[f, w], fim[f, w], fre[f, w + 1], fim[f, w + 1]
                for j in range(d):
                    a = sr[f, j] - x[t - 1, j]
                    b = si[f, j]
                    xin = x[t + w - 1, j]
                    sr[f, j] = cr * a - ci * b + xin * gr
                    si[f, j] = ci * a + cr * b + xin * gi
        for j in range(d):
            mt[j] = mean[j, t]
        for b in range(n_bins):
            hr, hi = dft_h[b].real, dft_h[b].imag
            f = 3 * b
            for j in range(d):
                yr = 0.5 * sr[f, j] - 0.25 * sr[f + 1, j] - 0.25 * sr[f + 2, j]   # Y_k of x - ref
                yi = 0.5 * si[f, j] - 0.25 * si[f + 1, j] - 0.25 * si[f + 2, j]
                pr = yr + ref[j] * hr                                              # absolute (paper)
                pi_ = yi + ref[j] * hi
                cr_ = yr - mt[j] * hr                                              # centred
                ci_ = yi - mt[j] * hi
                ep = pr * pr + pi_ * pi_
                enc = cr_ * cr_ + ci_ * ci_
                if b == 0:
                    m_abs = mt[j] + ref[j]
                    e_p = ec[j, t] + 2.0 * m_abs * bw[j, t] + m_abs * m_abs * h_sq
                    lp[j] = ep
                    lc[j] = 0.0
                    tot_p[j] = w * e_p + ep                  # Parseval: W Σ(hx)² + E_0 (+ E_{W/2})
                    tot_c[j] = w * ec[j, t] - enc            # W E_c - |Y^c_0|² (+ |Y^c_{W/2}|²)
                elif b < n_low:
                    lp[j] += ep
                    lc[j] += enc
                else:
                    tot_p[j] += ep
                    tot_c[j] += enc
        low_p = 0.0
        tp = 0.0
        frac = 0.0
        n_mov = 0
        for j in range(d):
            low_p += lp[j]
            tp += tot_p[j] / 2.0
            total_c = tot_c[j] / 2.0
            tv = tvw[j, t]
            if tv > _STILL_REL * max(1.0, abs(mt[j] + ref[j])) and total_c > _ENERGY_REL * tv * tv:
                frac += (total_c - lc[j]) / total_c
                n_mov += 1
        acc[6] += low_p / (tp + _SER_EPS)
        acc[7] += frac / n_mov if n_mov > 0 else 0.0
        acc[8] += 1.0


def warm() -> None:
    """Compile (or load from numba's cache) and run the kernel once on the production signature."""
    hann, freq, dft_h = spectral_tables(8, 2)
    ext = np.cumsum(np.ones((12, 2)), axis=0)
    acc = np.zeros(14)
    acc[4] = np.inf
    monitors_kernel(ext, 0, 0, np.array([1.0, 0.0, 100.0]), np.array([10, 5, 8, 0], dtype=np.int64), np.ones(2),
                    np.ones(2), acc, np.zeros(1, dtype=np.int64), np.zeros(2), hann, freq, dft_h)
