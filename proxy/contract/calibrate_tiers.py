"""The fitting rules of calibration, one function per tier, plus the held-out touch counts.

``fit_soft``: the α-conformal box and percentile rate limits (monitored). ``fit_hard``: the robot
envelope and margin-widened extreme rate limits (enforced). ``tier_touches``: how often episodes
break a tier. ``calibrate.py`` composes them (and cross-fits them for the alarm and the report).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from safecontract.proxy.contract.conformal import ConformalScorer, conformal_quantile_index

__all__ = ["HardFit", "SoftFit", "fit_hard", "fit_soft", "split_count", "summarise_touches", "tier_touches"]


def split_count(n: int, fraction: float) -> int:
    """round(n · fraction), halves up."""
    return int(math.floor(n * fraction + 0.5))


@dataclass
class SoftFit:
    """The soft tier fitted on some episodes (arrays (D,), env units)."""

    scorer: ConformalScorer
    q_hat: float          # may be inf
    q_rank: int
    lower: np.ndarray     # μ ± q̂σ (±inf when q̂ is), before any envelope
    upper: np.ndarray
    max_delta: np.ndarray
    max_accel: np.ndarray
    constant: np.ndarray  # joints whose σ hit the floor
    n_fit_frames: int
    n_rank_frames: int


@dataclass
class HardFit:
    """The hard tier fitted on some episodes (arrays (D,), env units)."""

    lower: np.ndarray
    upper: np.ndarray
    max_delta: np.ndarray
    max_accel: np.ndarray
    from_envelope: list[int]


def fit_soft(eps: Sequence[np.ndarray], fit_idx: Sequence[int], rank_idx: Sequence[int], cal_idx: Sequence[int],
             alpha: float, velocity_percentile: float) -> SoftFit:
    """μ/σ on the fitting episodes, scores of the ranking episodes, q̂ at 1-α; velocity and
    acceleration limits at ``velocity_percentile`` of within-episode |Δa| / |Δ²a| over ``cal_idx``."""
    fit = np.concatenate([eps[i] for i in fit_idx])
    rank = np.concatenate([eps[i] for i in rank_idx])
    mu = fit.mean(axis=0)
    std = fit.std(axis=0)  # population std (ddof=0)
    floor = 1e-6 * np.maximum(1.0, np.abs(mu))
    constant = np.flatnonzero(std < floor)
    sigma = np.maximum(std, floor)
    scorer = ConformalScorer(mu, sigma, (np.abs(rank - mu) / sigma).max(axis=1))
    k = conformal_quantile_index(scorer.n_cal, alpha)
    q_hat = scorer.quantile(alpha)
    deltas = [np.abs(np.diff(eps[i], axis=0)) for i in cal_idx if len(eps[i]) >= 2]
    if not deltas:
        raise ValueError("velocity limits need calibration episodes with at least 2 frames")
    max_delta = np.percentile(np.concatenate(deltas), velocity_percentile, axis=0)
    acc = [np.abs(np.diff(eps[i], n=2, axis=0)) for i in cal_idx if len(eps[i]) >= 3]
    max_accel = (np.percentile(np.concatenate(acc), velocity_percentile, axis=0) if acc
                 else np.full(mu.shape, math.inf))
    return SoftFit(scorer, q_hat, k, mu - q_hat * sigma, mu + q_hat * sigma, max_delta, max_accel, constant,
                   len(fit), len(rank))


def _episode_peaks(eps: Sequence[np.ndarray], order: int, dim: int) -> np.ndarray:
    """(D,) the largest per-episode peak of |Δ^order a| (0 when no episode is long enough)."""
    peaks = [np.abs(np.diff(e, n=order, axis=0)).max(axis=0) for e in eps if len(e) > order]
    return np.max(peaks, axis=0) if peaks else np.zeros(dim)


def fit_hard(eps: Sequence[np.ndarray], envelope: tuple[np.ndarray, np.ndarray] | None, margin: float) -> HardFit:
    """The enforced tier (the rule and its justification are in calibrate.py's docstring).

    Bounds: the envelope where it is finite, else the demonstrations' range widened by ``margin``
    about its centre. Rate limits: ``margin`` × the largest per-episode peak of |Δa| (|Δ²a|) over
    the episodes, floored so they are > 0.
    """
    allf = np.concatenate(eps)
    dim = allf.shape[1]
    lo_d, hi_d = allf.min(axis=0), allf.max(axis=0)
    centre, half = (lo_d + hi_d) / 2.0, (hi_d - lo_d) / 2.0
    half = np.maximum(half, 1e-6 * np.maximum(1.0, np.abs(centre)))
    lower, upper = centre - margin * half, centre + margin * half
    from_env: list[int] = []
    if envelope is not None:
        env_lo, env_hi = envelope
        fin_lo, fin_hi = np.isfinite(env_lo), np.isfinite(env_hi)
        lower = np.where(fin_lo, env_lo, lower)
        upper = np.where(fin_hi, env_hi, upper)
        from_env = np.flatnonzero(fin_lo & fin_hi).tolist()
        # The demos' range was widened past a one-sided envelope: never beyond it.
        lower = np.minimum(lower, upper)
    span = np.maximum(1.0, upper - lower)
    max_delta = np.maximum(margin * _episode_peaks(eps, 1, dim), 1e-9 * span)
    max_accel = np.maximum(margin * _episode_peaks(eps, 2, dim), 1e-9 * span)
    return HardFit(lower, upper, max_delta, max_accel, from_env)


def tier_touches(eps: Sequence[np.ndarray], lower: np.ndarray, upper: np.ndarray, max_delta: np.ndarray,
                 max_accel: np.ndarray | None) -> dict[str, list[np.ndarray]]:
    """Per episode: (T,) bool per kind, True where a frame breaks that limit (strictly beyond it)."""
    out: dict[str, list[np.ndarray]] = {"bounds": [], "velocity": [], "acceleration": []}
    for e in eps:
        t = e.shape[0]
        out["bounds"].append(((e < lower) | (e > upper)).any(axis=1))
        v = np.zeros(t, dtype=bool)
        if t >= 2:
            v[1:] = (np.abs(np.diff(e, axis=0)) > max_delta).any(axis=1)
        out["velocity"].append(v)
        a = np.zeros(t, dtype=bool)
        if max_accel is not None and t >= 3:
            a[2:] = (np.abs(np.diff(e, n=2, axis=0)) > max_accel).any(axis=1)
        out["acceleration"].append(a)
    return out


def summarise_touches(per_episode: Sequence[dict[str, list[np.ndarray]]]) -> dict[str, object]:
    """Fractions of frames / episodes that break any limit, and of frames per kind (JSON-safe)."""
    kinds = ("bounds", "velocity", "acceleration")
    frames = {k: np.concatenate([np.concatenate(p[k]) for p in per_episode if p[k]]) for k in kinds}
    any_frame = frames["bounds"] | frames["velocity"] | frames["acceleration"]
    ep_any = [bool(np.any([p[k][i].any() for k in kinds])) for p in per_episode for i in range(len(p["bounds"]))]
    n_f = int(any_frame.size)
    return {"frames": float(any_frame.mean()) if n_f else None,
            "episodes": float(np.mean(ep_any)) if ep_any else None,
            "by_kind": {k: float(frames[k].mean()) if n_f else None for k in kinds},
            "n_frames": n_f, "n_episodes": len(ep_any)}
