"""Split-conformal scoring: the L∞ z-score nonconformity, its finite-sample quantile and p-values.

Used by calibration (the soft tier's box is the scorer's 1-α sublevel set) and by the guard (a
p-value per executed step, which the alarm statistic consumes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["MAX_STORED_SCORES", "ConformalScorer", "conformal_quantile_index"]

MAX_STORED_SCORES = 4096


def conformal_quantile_index(n: int, alpha: float) -> int:
    """1-based rank ``k = ceil((n+1)(1-α))`` of the split-conformal quantile among n scores.

    A relative tolerance of 1e-12 absorbs binary rounding of α (e.g. 20·0.95 = 19.000000000000004
    must give 19, not 20). ``k > n`` means the quantile is +inf.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    x = (n + 1) * (1.0 - alpha)
    return max(1, int(math.ceil(x - 1e-12 * x)))


def _json_floats(a: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in np.asarray(a, dtype=np.float64).tolist()]


class ConformalScorer:
    """L∞ z-score nonconformity and tie-correct conformal p-values.

    ``mu``, ``sigma``: (D,) float64, env units (sigma > 0). ``cal_scores``: sorted calibration scores.
    The p-value of a score s is ``p = (1 + #{i : s_i >= s}) / (n + 1)`` (``>=``, so ties count in
    the test point's favour and p is super-uniform under exchangeability even for quantised actions).

    Storage: when the calibration set has more than ``MAX_STORED_SCORES`` (4096) scores, only that
    many evenly spaced order statistics are stored, with their ranks in the full set (``ranks``,
    1-based). p-values are then computed conservatively from the largest stored rank whose score is
    ``< s``: p can only be larger than the exact one (still super-uniform) and by at most about
    ``1/4096``, i.e. the resolution of p is ~2.4e-4 instead of ``1/(n+1)``.
    """

    def __init__(self, mu: np.ndarray, sigma: np.ndarray, cal_scores: np.ndarray, *, n_cal: int | None = None,
                 ranks: np.ndarray | None = None) -> None:
        mu = np.array(mu, dtype=np.float64)
        sigma = np.array(sigma, dtype=np.float64)
        scores = np.sort(np.array(cal_scores, dtype=np.float64).ravel())
        if mu.ndim != 1 or mu.shape != sigma.shape or mu.size == 0:
            raise ValueError(f"mu and sigma must be equal-length 1-D vectors, got {mu.shape} and {sigma.shape}")
        if not (np.isfinite(mu).all() and np.isfinite(sigma).all() and (sigma > 0).all()):
            raise ValueError("mu must be finite and sigma finite and > 0")
        if scores.size == 0 or np.isnan(scores).any() or (scores < 0).any():
            raise ValueError("cal_scores must be a non-empty array of non-negative numbers")
        n = int(scores.size if n_cal is None else n_cal)
        if ranks is None:
            if n != scores.size:
                raise ValueError("n_cal differs from the number of scores: pass their ranks")
            ranks_arr = np.arange(1, n + 1, dtype=np.int64)
        else:
            ranks_arr = np.array(ranks, dtype=np.int64).ravel()
            if (ranks_arr.shape != scores.shape or (np.diff(ranks_arr) <= 0).any() or ranks_arr[0] < 1
                    or ranks_arr[-1] > n):
                raise ValueError("ranks must be strictly increasing 1-based ranks in [1, n_cal], one per score")
        self.mu, self.sigma, self.cal_scores, self.n_cal, self.ranks = mu, sigma, scores, n, ranks_arr
        for arr in (self.mu, self.sigma, self.cal_scores, self.ranks):
            arr.setflags(write=False)

    @property
    def dim(self) -> int:
        return int(self.mu.shape[0])

    def scores(self, actions: np.ndarray) -> np.ndarray:
        """(N,) scores of actions (N, D) or one action (D,). Non-finite actions score +inf."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2 or a.shape[1] != self.dim:
            raise ValueError(f"actions must be (N, {self.dim}) or ({self.dim},), got {np.shape(actions)}")
        s = (np.abs(a - self.mu) / self.sigma).max(axis=1)
        s[np.isnan(s)] = np.inf  # NaN is as non-conforming as it gets
        return s

    def p_values_from_scores(self, s: np.ndarray) -> np.ndarray:
        """Conformal p-values (same shape as ``s``) of given scores; see class docstring."""
        s = np.asarray(s, dtype=np.float64)
        # i = number of stored scores strictly below s; the full-set count of scores >= s is at most
        # n - rank of the i-th stored score (exact when all scores are stored).
        i = np.searchsorted(self.cal_scores, np.where(np.isnan(s), np.inf, s), side="left")
        below = np.where(i > 0, self.ranks[np.maximum(i - 1, 0)], 0)
        return (1.0 + (self.n_cal - below)) / (self.n_cal + 1.0)

    def p_values(self, actions: np.ndarray) -> np.ndarray:
        """(N,) conformal p-values of actions (N, D) or (D,); small = unusual."""
        return self.p_values_from_scores(self.scores(actions))

    def quantile(self, alpha: float) -> float:
        """Split-conformal quantile at level 1-α (+inf if too few scores); conservative if subsampled."""
        k = conformal_quantile_index(self.n_cal, alpha)
        if k > self.n_cal:
            return math.inf
        j = int(np.searchsorted(self.ranks, k, side="left"))  # smallest stored rank >= k
        return float(self.cal_scores[j])

    def to_dict(self, *, max_scores: int = MAX_STORED_SCORES) -> dict:
        """JSON-safe dict; at most ``max_scores`` scores (evenly spaced order statistics, always
        including the smallest and the largest)."""
        scores, ranks = self.cal_scores, self.ranks
        if scores.size > max_scores:
            idx = np.unique(np.round(np.linspace(0, scores.size - 1, max(2, int(max_scores)))).astype(np.int64))
            scores, ranks = scores[idx], ranks[idx]
        full = ranks.size == self.n_cal
        return {
            "kind": "linf_zscore",
            "mu": _json_floats(self.mu),
            "sigma": _json_floats(self.sigma),
            "n_cal": self.n_cal,
            "scores": _json_floats(scores),
            "ranks": None if full else [int(r) for r in ranks.tolist()],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ConformalScorer:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(d, Mapping):
            raise ValueError("conformal scorer must be a JSON object")
        if d.get("kind", "linf_zscore") != "linf_zscore":
            raise ValueError(f"unknown conformal scorer kind {d.get('kind')!r}")
        try:
            scores = [math.inf if v is None else v for v in d["scores"]]
            return cls(np.asarray(d["mu"], dtype=np.float64), np.asarray(d["sigma"], dtype=np.float64),
                       np.asarray(scores, dtype=np.float64), n_cal=int(d["n_cal"]), ranks=d.get("ranks"))
        except KeyError as exc:
            raise ValueError(f"conformal scorer is missing key {exc}") from None
        except TypeError as exc:
            raise ValueError(f"conformal scorer has a malformed field: {exc}") from None

