"""Statistics for monitor selection and success-rate comparisons (scipy.stats underneath).

Conventions: failure is the positive class and a metric is used **as oriented** (higher = more failure-like);
nothing is ever flipped, so a monitor that is worse than chance reports an AUROC below 0.5.
AUROC = U / (n_f · n_s) with U the Mann–Whitney statistic of (failures, successes) = P(f > s) + ½ P(f = s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats as sst

from safecontract.proxy.selection.schema import BOOTSTRAP_SCHEMES

_BATCH_ELEMENTS = 2_000_000


def _sample(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or Inf")
    return a


def auroc(scores_fail: Sequence[float] | np.ndarray, scores_succ: Sequence[float] | np.ndarray) -> float:
    """AUROC of a metric for failure (positive) vs success, ties counted ½; in [0, 1], 0.5 = chance."""
    f, s = _sample(scores_fail, "scores_fail"), _sample(scores_succ, "scores_succ")
    u = sst.mannwhitneyu(f, s, alternative="greater").statistic
    return float(u) / (f.size * s.size)


def mann_whitney_p(scores_fail: Sequence[float] | np.ndarray, scores_succ: Sequence[float] | np.ndarray,
                   *, method: str = "auto") -> float:
    """One-sided Mann–Whitney p-value for H1: failures score higher (scipy's default method, as the paper).

    ``method="auto"`` is exact for small samples without ties and otherwise the normal approximation with tie
    and continuity correction. A metric constant over both classes carries no evidence: p = 1.
    """
    f, s = _sample(scores_fail, "scores_fail"), _sample(scores_succ, "scores_succ")
    if np.ptp(np.concatenate((f, s))) == 0:
        return 1.0  # scipy returns NaN here (zero variance); no evidence of a difference
    return float(sst.mannwhitneyu(f, s, alternative="greater", method=method).pvalue)


def auroc_rows(fail: np.ndarray, succ: np.ndarray, axis: int = -1) -> np.ndarray:
    """Vectorised AUROC along ``axis`` of (..., n_f) and (..., n_s) arrays via mid-ranks of the pooled sample."""
    f = np.moveaxis(fail, axis, -1)
    s = np.moveaxis(succ, axis, -1)
    nf, ns = f.shape[-1], s.shape[-1]
    ranks = sst.rankdata(np.concatenate((f, s), axis=-1), axis=-1)   # average ranks → ties count ½
    u = ranks[..., :nf].sum(axis=-1) - nf * (nf + 1) / 2.0
    return u / (nf * ns)


def bootstrap_auroc_ci(scores_fail: Sequence[float] | np.ndarray, scores_succ: Sequence[float] | np.ndarray,
                       *, resamples: int = 2000, seed: int = 0, level: float = 0.95,
                       scheme: str = "stratified") -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the AUROC, seeded and vectorised.

    scheme ``"stratified"``: resample failures and successes separately (class sizes fixed), via
    ``scipy.stats.bootstrap`` (two independent samples, percentile method) with a rank-based AUROC computed on
    the whole (B, n) resample matrix at once. ``"pooled"``: resample all episodes together (class sizes vary;
    resamples with an empty class are redrawn). Returns (lower, upper) in [0, 1].
    """
    f, s = _sample(scores_fail, "scores_fail"), _sample(scores_succ, "scores_succ")
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) or resamples < 100:
        raise ValueError(f"resamples must be an integer >= 100, got {resamples!r}")
    if not (0.0 < level < 1.0):
        raise ValueError(f"level must be in (0, 1), got {level}")
    if scheme not in BOOTSTRAP_SCHEMES:
        raise ValueError(f"scheme must be one of {BOOTSTRAP_SCHEMES}, got {scheme!r}")
    rng = np.random.default_rng(seed)
    # Resamples per vectorised batch: bounds memory to ~_BATCH_ELEMENTS floats per (B, n) matrix.
    batch = max(1, _BATCH_ELEMENTS // (f.size + s.size))
    if np.ptp(np.concatenate((f, s))) == 0:
        return 0.5, 0.5  # every resample of a constant metric has AUROC 0.5
    if scheme == "stratified":
        res = sst.bootstrap((f, s), auroc_rows, n_resamples=int(resamples), vectorized=True, paired=False,
                            confidence_level=level, method="percentile", rng=rng, batch=batch)
        lo, hi = res.confidence_interval
        return float(lo), float(hi)
    # Pooled: draw episode indices; keep only resamples with both classes present, topping up until B are kept.
    x = np.concatenate((f, s))
    is_fail = np.r_[np.ones(f.size, bool), np.zeros(s.size, bool)]
    n, aucs, kept = x.size, [], 0
    while kept < resamples:
        idx = rng.integers(0, n, size=(min(int(resamples) - kept, batch), n))
        lab = is_fail[idx]
        nf_row = lab.sum(axis=1)
        ok = (nf_row > 0) & (nf_row < n)
        idx, lab, nf_row = idx[ok], lab[ok], nf_row[ok]
        if idx.shape[0] == 0:
            continue
        ranks = sst.rankdata(x[idx], axis=1)
        u = (ranks * lab).sum(axis=1) - nf_row * (nf_row + 1) / 2.0
        aucs.append(u / (nf_row * (n - nf_row)))
        kept += idx.shape[0]
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(np.concatenate(aucs), [tail, 100.0 - tail])
    return float(lo), float(hi)


def holm(p_values: Sequence[float] | np.ndarray) -> np.ndarray:
    """Holm–Bonferroni adjusted p-values (same order as the input; family-wise error control).

    p_(i) sorted ascending → max_{j ≤ i} min(1, (m − j + 1) p_(j)).
    """
    p = np.asarray(p_values, dtype=np.float64).ravel()
    if p.size == 0:
        return p.copy()
    if np.isnan(p).any() or (p < 0).any() or (p > 1).any():
        raise ValueError("p-values must be in [0, 1]")
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out


def wilson_ci(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials, clipped to [0, 1] (the paper's z = 1.96)."""
    if isinstance(k, bool) or isinstance(n, bool) or int(k) != k or int(n) != n:
        raise ValueError(f"k and n must be integers, got k={k!r}, n={n!r}")
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need n >= 1 and 0 <= k <= n, got k={k}, n={n}")
    if not (z > 0 and math.isfinite(z)):
        raise ValueError(f"z must be finite and > 0, got {z}")
    ph = k / n
    z2 = z * z
    centre = (ph + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(ph * (1 - ph) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact_p(successes_a: int, n_a: int, successes_b: int, n_b: int) -> float:
    """Two-sided Fisher exact p-value that conditions a and b have the same success rate.

    Table [[succ_a, fail_a], [succ_b, fail_b]] (independent samples), ``scipy.stats.fisher_exact``.
    """
    vals = (successes_a, n_a, successes_b, n_b)
    if any(isinstance(v, bool) or int(v) != v for v in vals):
        raise ValueError(f"counts must be integers, got {vals}")
    if n_a < 1 or n_b < 1 or not (0 <= successes_a <= n_a) or not (0 <= successes_b <= n_b):
        raise ValueError(f"need n >= 1 and 0 <= successes <= n, got {vals}")
    table = [[int(successes_a), int(n_a - successes_a)], [int(successes_b), int(n_b - successes_b)]]
    return float(sst.fisher_exact(table, alternative="two-sided").pvalue)
