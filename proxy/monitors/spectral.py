"""Spectral monitor kernels: the paper's spectral-energy ratio and the corrected high-frequency fraction.

``spectral_window_scores`` is the literal (offline, FFT) reference; ``SpectralKernel`` computes the
same numbers for every window of a block with a few matrix products (the streaming hot path).
"""

from __future__ import annotations

import numpy as np

from safecontract.proxy.monitors.config import MonitorConfig

__all__ = ["SpectralKernel", "spectral_window_scores"]

_SER_EPS = 1e-10
# A joint whose window standard deviation is below this (relative to its level, floor 1 unit) is "still":
# its mean-removed spectrum is rounding noise, so the corrected spectral metric skips it.
_STILL_REL = 1e-9
# ... and one whose mean-removed window energy is below this times (window variation)² carries no spectrum.
_ENERGY_REL = 1e-18


def spectral_window_scores(windows: np.ndarray, config: MonitorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-window spectral scores, literal definitions (offline reference).

    windows: (N, D, W) raw actions → (paper SER (N,), corrected high-frequency fraction (N,)).
    """
    w = windows.shape[2]
    hann = np.hanning(w)
    c = config.spectral_cutoff_bin
    # Paper: no mean removal, bins 0..c−1 low, energies summed over joints.
    e = np.abs(np.fft.rfft(windows * hann, axis=-1)) ** 2                       # (N, D, W//2+1)
    ser = e[:, :, :c].sum(axis=(1, 2)) / (e.sum(axis=(1, 2)) + _SER_EPS)
    # Corrected: remove the window mean so position (DC) cannot dominate; exclude bin 0, ratio per joint.
    mean = windows.mean(axis=-1)
    ec = np.abs(np.fft.rfft((windows - mean[..., None]) * hann, axis=-1)) ** 2
    total = ec[:, :, 1:].sum(axis=-1)                                          # (N, D)
    low = ec[:, :, 1:c].sum(axis=-1)
    window_tv = np.abs(np.diff(windows, axis=-1)).sum(axis=-1)
    return ser, _hf_fraction(low, total, window_tv, mean)


def _hf_fraction(low: np.ndarray, total: np.ndarray, window_tv: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """(N,) corrected score: mean over moving joints of 1 − low/total; (N, D) inputs, excluding DC."""
    # A joint is still in a window when its total variation there is rounding-level relative to its level:
    # its mean-removed spectrum would be noise. Decided on the variation (exactly 0 for a held joint).
    # The energy test catches motion the window hides (Hann's end samples are 0): the remaining energy is
    # then rounding noise of the centring, whose size depends on how it was computed.
    moving = (window_tv > _STILL_REL * np.maximum(1.0, np.abs(mean))) & (total > _ENERGY_REL * window_tv**2)
    frac = np.divide(total - low, total, out=np.zeros_like(total), where=moving)
    n_moving = moving.sum(axis=1)
    return np.divide(frac.sum(axis=1), n_moving, out=np.zeros(frac.shape[0]), where=n_moving > 0)


def _windows(block: np.ndarray, w: int) -> np.ndarray:
    """(L, D) C-contiguous float64 → (L − w + 1, D, w) read-only strided view of all length-w windows.

    Same as ``sliding_window_view(block, w, axis=0)`` without its per-call Python overhead (hot path).
    """
    n, d = block.shape
    s = block.strides[0]
    v = np.ndarray((n - w + 1, d, w), dtype=block.dtype, buffer=block, strides=(s, block.strides[1], s))
    v.flags.writeable = False
    return v


class SpectralKernel:
    """Both spectral scores of every length-W window of a block, from a few matrix products.

    Equals ``spectral_window_scores`` to rounding. The one-sided DFT of the Hann-windowed signal is a fixed
    linear map of the window, and so is the DFT of the mean-removed windowed signal (the mean is linear too:
    Y_k = Σ_t x_t (h_t f_kt − H_k / W), H = DFT of the window itself). So all windows of a block go through
    (N·D, W) @ (W, n_cols) products on strided views: no window copies, no FFT per call. The paper's score
    needs only its low bins plus Parseval for the total; the corrected one needs every non-DC bin, computed
    directly (a Parseval total would subtract large numbers). The corrected score works on the block minus its
    first row (the mean-removed spectrum does not depend on a shift), keeping the centring's cancellation at
    the scale of the block's displacement rather than its position.
    """

    def __init__(self, config: MonitorConfig) -> None:
        w = config.spectral_window
        self.w, c = w, config.spectral_cutoff_bin
        hann = np.hanning(w)
        ang = 2 * np.pi * np.outer(np.arange(w), np.arange(w // 2 + 1)) / w
        re, im = np.cos(ang) * hann[:, None], -np.sin(ang) * hann[:, None]      # (W, n_bins) each
        # Paper: only the low bins 0..c−1 (Re, Im) and the edge bins are needed; the one-sided total follows
        # from Parseval: Σ_{k=0}^{W//2} E_k = (W·Σ(h·x)² + E_0 + E_{W/2}) / 2 for even W, (W·Σ(h·x)² + E_0) / 2
        # for odd W (every other bin appears twice in the full spectrum). All terms are >= 0: no cancellation.
        self.has_nyquist = w % 2 == 0
        edge = re[:, [w // 2]] if self.has_nyquist else np.zeros((w, 0))
        self.mat_paper = np.ascontiguousarray(np.hstack((re[:, :c], im[:, 1:c], edge)))
        self.n_low_paper = 2 * c - 1
        self.hann_sq = hann * hann
        # Corrected: fold the mean removal into the map, drop the DC bin.
        re_c = re - re.sum(axis=0) / w
        im_c = im - im.sum(axis=0) / w
        self.mat_nodc = np.ascontiguousarray(np.hstack((re_c[:, 1:c], im_c[:, 1:c], re_c[:, c:], im_c[:, c:])))
        self.n_low_nodc = 2 * (c - 1)

    def __call__(self, block: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """block: (L, D) C-contiguous, L >= W → (paper SER, corrected score), each (L − W + 1,)."""
        w = self.w
        xp = _windows(block, w) @ self.mat_paper                               # (N, D, 2c − 1 [+ 1])
        lp = self.n_low_paper
        low = np.einsum("ndk,ndk->n", xp[..., :lp], xp[..., :lp])
        energy = (_windows(block * block, w) @ self.hann_sq).sum(axis=1)       # Σ_{t,j} (h·x)²
        dc_edge = np.einsum("nd,nd->n", xp[..., 0], xp[..., 0])                 # E_0 (+ E_{W/2} below)
        if self.has_nyquist:
            dc_edge += np.einsum("nd,nd->n", xp[..., -1], xp[..., -1])
        ser = low / ((w * energy + dc_edge) / 2 + _SER_EPS)
        ref = block[0]
        x = block - ref
        xc = _windows(x, w) @ self.mat_nodc
        lc = self.n_low_nodc
        low_c = np.einsum("ndk,ndk->nd", xc[..., :lc], xc[..., :lc])
        total_c = np.einsum("ndk,ndk->nd", xc, xc)
        # Window total variation and mean from prefix sums over the block (local, so no long-run drift).
        zero = np.zeros((1, x.shape[1]))
        cs = np.cumsum(np.abs(np.diff(x, axis=0)), axis=0)
        window_tv = cs[w - 2:] - np.vstack((zero, cs[:-(w - 1)]))
        cm = np.cumsum(x, axis=0)
        mean = (cm[w - 1:] - np.vstack((zero, cm[:-w]))) / w + ref
        return ser, _hf_fraction(low_c, total_c, window_tv, mean)

