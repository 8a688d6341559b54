"""Calibration of a two-tier :class:`Contract` and its episode-calibrated alarm from demonstrations.

Procedure (``calibrate``):

1. **Episode-level split** (never frame-level: frames of one episode are strongly dependent).
   Episodes are permuted with ``np.random.default_rng(seed)``; the first ``round(cal_fraction·n)``
   are *calibration* episodes, the rest *holdout* (coverage numbers, and one fold of step 6).
2. **Soft tier** (monitored only) from the calibration episodes, split again by episode into a
   **fitting** part (per-joint mean μ and population std σ) and a **ranking** part whose frames are
   scored (disjoint, so ranking scores and a new frame's score are exchangeable given μ/σ).
   Nonconformity ``s(a) = max_j |a_j - μ_j| / σ_j``; σ_j floored at ``1e-6 · max(1, |μ_j|)``
   (``constant_joints``). ``q̂`` = the ``ceil((n+1)(1-α))``-th smallest ranking score; if that rank
   exceeds n the envelope is used if finite, else ``ValueError``. Box ``μ ± q̂σ`` ∩ envelope.
   Velocity / acceleration: the ``velocity_percentile`` of within-episode |Δa| / |Δ²a|.
3. **Hard tier** (enforced) from all episodes. Bounds: the robot ``envelope`` (PushT's workspace,
   MJCF joint ranges) where it is finite, else the demonstrations' range widened ``hard_margin``
   times about its centre. Rate limits: ``hard_margin`` (1.5) × the largest per-episode peak of
   |Δa| (|Δ²a|) over the n episodes. Why this rule: the peak of a new episode exchangeable with
   the n is above the largest of theirs with probability <= 1/(n+1) per joint, distribution-free
   (it is the top conformal quantile over *episodes*); the 1.5 margin makes that event a fault
   rather than a fast demonstration for any tail short of 1.5× the observed extreme, and is far
   below what a jump (a spike, a quantised step, a stale chunk) needs. Unlike a per-frame
   percentile it does not fire on the ~1 % fastest frames of every good episode. The report counts
   how often held-out demos touch it (cross-fitted), which should be ~0.
4. The soft tier is clipped into the hard one (it must lie inside).
5. ``state_key``: the observation key of the robot's position, stored for the guard's holds.
6. **Alarm** (``safecontract.proxy.alarm.episode_alarm``): K folds (``alarm_folds``, default 1/(1-cal_fraction) = 5)
   whose first is the holdout; for each fold, steps 2-4 and the evidence model are refitted on the
   other folds and every held-out episode is replayed step by step exactly as the guard sees it;
   the threshold is the ``ceil((n+1)(1-β))``-th smallest of the n episode maxima. The deployed
   model is the holdout fold's (fitted on the calibration episodes), so the holdout's maxima are an
   exact split-conformal set; the other folds' maxima make it cross-conformal (P(alarm) <= 2β in the
   worst case, Barber et al. 2021; ≈ β when refits change little, which the report's leave-one-out
   rate and the tests measure). With n < 1/β − 1 episodes the largest maximum is used and the
   report says the guarantee is only 1/(n+1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from safecontract.proxy.alarm.episode_alarm import EvidenceModel, calibrate_threshold, episode_maximum
from safecontract.proxy.contract.calibrate_tiers import (
    HardFit,
    SoftFit,
    fit_hard,
    fit_soft,
    split_count,
    summarise_touches,
    tier_touches,
)
from safecontract.proxy.contract.calibration_report import CalibrationReport
from safecontract.proxy.contract.conformal import MAX_STORED_SCORES, ConformalScorer, conformal_quantile_index
from safecontract.proxy.contract.model import AlarmCalibration, Contract, SoftTier

__all__ = ["MAX_STORED_SCORES", "CalibrationReport", "ConformalScorer", "calibrate", "conformal_quantile_index"]


def _validate_episodes(episodes: Sequence[np.ndarray]) -> list[np.ndarray]:
    if isinstance(episodes, np.ndarray):
        raise ValueError("episodes must be a list of (T_i, D) arrays, not one array (split it by episode)")
    try:
        eps = list(episodes)
    except TypeError:
        raise ValueError("episodes must be a sequence of (T_i, D) arrays") from None
    if not eps:
        raise ValueError("no episodes given")
    out: list[np.ndarray] = []
    dim = None
    for i, ep in enumerate(eps):
        try:
            a = np.asarray(ep)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"episode {i} is not a rectangular array: {exc}") from None
        if a.dtype == object or a.dtype.kind not in "iuf":
            raise ValueError(f"episode {i} must hold real numbers, got dtype {a.dtype}")
        if a.ndim != 2:
            raise ValueError(f"episode {i} must be 2-D (T, D), got shape {a.shape}")
        if a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(f"episode {i} is empty (shape {a.shape})")
        if dim is None:
            dim = a.shape[1]
        elif a.shape[1] != dim:
            raise ValueError(f"episode {i} has D={a.shape[1]} joints, episode 0 has D={dim}")
        a = a.astype(np.float64)
        if not np.isfinite(a).all():
            t, j = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"episode {i} contains NaN/Inf (first at frame {t}, joint {j})")
        out.append(a)
    return out


def _envelope(envelope: tuple[np.ndarray, np.ndarray] | None, dim: int) -> tuple[np.ndarray, np.ndarray] | None:
    if envelope is None:
        return None
    try:
        env_lo, env_hi = (np.asarray(e, dtype=np.float64) for e in envelope)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"envelope must be (lower, upper) numeric vectors: {exc}") from None
    if env_lo.shape != (dim,) or env_hi.shape != (dim,):
        raise ValueError(f"envelope vectors must have shape ({dim},), got {env_lo.shape} and {env_hi.shape}")
    if np.isnan(env_lo).any() or np.isnan(env_hi).any() or (env_lo > env_hi).any():
        raise ValueError("envelope must be NaN-free with lower <= upper")
    return env_lo, env_hi


def _compose(soft: SoftFit, hard: HardFit, env: tuple[np.ndarray, np.ndarray] | None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Final soft (lower, upper, max_delta, max_accel): the soft fit ∩ envelope ∩ hard tier."""
    lower, upper = soft.lower, soft.upper
    if env is not None:
        lower, upper = np.maximum(lower, env[0]), np.minimum(upper, env[1])
    lower, upper = np.maximum(lower, hard.lower), np.minimum(upper, hard.upper)
    span = np.maximum(1.0, np.where(np.isfinite(upper - lower), upper - lower, 1.0))
    max_delta = np.minimum(np.maximum(soft.max_delta, 1e-9 * span), hard.max_delta)
    max_accel = np.minimum(np.maximum(soft.max_accel, 1e-9 * span), hard.max_accel)
    return lower, upper, max_delta, max_accel


def _folds(order: np.ndarray, n_cal: int, k: int) -> list[np.ndarray]:
    """Fold 0 = the holdout (if any), then the calibration episodes in k-1 parts; empty ones dropped."""
    hold, cal = order[n_cal:], order[:n_cal]
    parts = [hold] + list(np.array_split(cal, k - 1)) if hold.size else list(np.array_split(order, k))
    return [p for p in parts if p.size]


def calibrate(
    episodes: Sequence[np.ndarray],
    *,
    alpha: float = 0.05,
    beta: float = 0.05,
    cal_fraction: float = 0.8,
    velocity_percentile: float = 99.0,
    seed: int = 0,
    envelope: tuple[np.ndarray, np.ndarray] | None = None,
    joint_names: Sequence[str] | None = None,
    name: str = "contract",
    fit_fraction: float = 0.5,
    state_key: str | None = None,
    hard_margin: float = 1.5,
    alarm_folds: int | None = None,
) -> tuple[Contract, CalibrationReport]:
    """Calibrate a two-tier contract and its alarm from demonstration episodes ((T_i, D), env units).

    See the module docstring for the procedure. ``alpha``: the soft box's miscoverage; ``beta``:
    target P(a nominal episode alarms). ``cal_fraction`` of the episodes (rounded, at least 2, at
    least one left for holdout unless ``cal_fraction == 1``) calibrate the soft tier;
    ``fit_fraction`` of those fit μ/σ. Needs >= 2 episodes (3 with a holdout). ``envelope``:
    optional (lower, upper) (D,) robot limits (±inf where unknown). ``state_key``: observation key
    of the robot's current position (action units), for holds before any executed action.

    Returns the contract (``metadata["calibration"]`` = the report's dict) and the report.
    """
    eps = _validate_episodes(episodes)
    for nm, v, lo, hi, lo_open, hi_open in (("alpha", alpha, 0, 1, True, True), ("beta", beta, 0, 1, True, True),
                                            ("cal_fraction", cal_fraction, 0, 1, True, False),
                                            ("fit_fraction", fit_fraction, 0, 1, True, True),
                                            ("velocity_percentile", velocity_percentile, 0, 100, True, False)):
        if not ((lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)):
            raise ValueError(f"{nm} must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}, got {v!r}")
    if not (math.isfinite(hard_margin) and hard_margin >= 1.0):
        raise ValueError(f"hard_margin must be >= 1, got {hard_margin!r}")
    n = len(eps)
    dim = eps[0].shape[1]
    want_holdout = cal_fraction < 1.0
    min_eps = 3 if want_holdout else 2
    if n < min_eps:
        raise ValueError(f"need at least {min_eps} episodes for an episode-level split (fit / rank"
                         f"{' / holdout' if want_holdout else ''}), got {n}")
    n_cal = min(max(split_count(n, cal_fraction), 2), n - 1 if want_holdout else n)
    n_fit = min(max(split_count(n_cal, fit_fraction), 1), n_cal - 1)
    env = _envelope(envelope, dim)

    order = np.random.default_rng(seed).permutation(n)
    cal_idx, hold_idx = order[:n_cal], order[n_cal:]
    fit_idx, rank_idx = cal_idx[:n_fit], cal_idx[n_fit:]
    soft = fit_soft(eps, fit_idx, rank_idx, cal_idx, alpha, velocity_percentile)
    warnings: list[str] = []
    if not math.isfinite(soft.q_hat):
        if env is None or not (np.isfinite(env[0]).all() and np.isfinite(env[1]).all()):
            raise ValueError(
                f"too few ranking frames for alpha={alpha}: the conformal quantile needs "
                f"ceil((n+1)(1-alpha)) = {soft.q_rank} <= n = {soft.scorer.n_cal}; give more demonstrations, a "
                "larger alpha, or a finite envelope to fall back to")
        warnings.append(f"conformal quantile is infinite ({soft.scorer.n_cal} ranking frames, alpha={alpha}); "
                        "soft bounds are the envelope")
    hard = fit_hard(eps, env, hard_margin)
    clipped: list[int] = []
    if env is not None:
        clipped = np.flatnonzero((soft.lower < env[0]) | (soft.upper > env[1])).tolist()
        outside = np.flatnonzero(np.maximum(soft.lower, env[0]) > np.minimum(soft.upper, env[1]))
        if outside.size:
            raise ValueError(f"calibrated bounds lie entirely outside the envelope at joints {outside.tolist()}: "
                             "the demonstrations and the envelope disagree (units? joint order?)")
        beyond = np.flatnonzero((np.concatenate(eps) < env[0]).any(0) | (np.concatenate(eps) > env[1]).any(0))
        if beyond.size:
            warnings.append(f"demonstrations leave the envelope at joints {beyond.tolist()}; the hard tier will "
                            "change those actions")
    if soft.constant.size:
        warnings.append(f"joints {soft.constant.tolist()} never move in the fitting episodes; their bounds pin them")
    lower, upper, max_delta, max_accel = _compose(soft, hard, env)

    # ---- cross-fitted alarm threshold and tier touches (module docstring, step 6)
    # Default: folds the size of the holdout, so every fold model is fitted on as many episodes as
    # the deployed one (1 / (1 - cal_fraction) folds; 5 without a holdout).
    k_folds = int(alarm_folds) if alarm_folds is not None else (
        max(2, round(1.0 / (1.0 - cal_fraction))) if want_holdout else 5)
    if k_folds < 2:
        raise ValueError(f"alarm_folds must be >= 2, got {alarm_folds!r}")
    maxima = np.full(n, np.nan)
    hard_t: list[dict[str, list[np.ndarray]]] = []
    soft_t: list[dict[str, list[np.ndarray]]] = []
    deployed: EvidenceModel | None = None
    for f, held in enumerate(_folds(order, n_cal, min(k_folds, n))):
        held_set = set(held.tolist())
        train = np.array([i for i in order if i not in held_set])
        if train.size < 2:
            continue
        tr_fit = min(max(split_count(train.size, fit_fraction), 1), train.size - 1)
        s_f = soft if (f == 0 and hold_idx.size) else fit_soft(eps, train[:tr_fit], train[tr_fit:], train, alpha,
                                                               velocity_percentile)
        h_f = fit_hard([eps[i] for i in train], env, hard_margin)
        lo_f, hi_f, v_f, a_f = _compose(s_f, h_f, env)
        model = EvidenceModel.fit([eps[i] for i in train], position=s_f.scorer, max_delta=v_f, max_accel=a_f,
                                  hard=h_f)
        if f == 0 and hold_idx.size:
            deployed = model
        held_eps = [eps[i] for i in held]
        for i in held:
            maxima[i] = episode_maximum(model, eps[i])
        hard_t.append(tier_touches(held_eps, h_f.lower, h_f.upper, h_f.max_delta, h_f.max_accel))
        soft_t.append(tier_touches(held_eps, lo_f, hi_f, v_f, a_f))
    if deployed is None:
        deployed = EvidenceModel.fit(eps, position=soft.scorer, max_delta=max_delta, max_accel=max_accel, hard=hard)
    tc = calibrate_threshold(maxima[np.isfinite(maxima)], beta)
    if not tc.enough:
        warnings.append(f"only {tc.n_episodes} held-out episodes: the alarm's guarantee at beta={beta:g} needs "
                        f">= {max(1, math.ceil(1 / beta - 1e-9) - 1)}; it holds only at {tc.guarantee:.3f}")
    alarm_info = {"kind": "episode_cusum", "beta": float(beta), "threshold": tc.threshold, "rank": tc.rank,
                  "n_episodes": tc.n_episodes, "guarantee": tc.guarantee, "enough": tc.enough,
                  "loo_rate": tc.loo_rate, "folds": min(k_folds, n),
                  "maxima": [float(m) if math.isfinite(m) else None for m in maxima.tolist()]}
    alarm = AlarmCalibration(kind="episode_cusum", threshold=tc.threshold, beta=beta, n_episodes=tc.n_episodes,
                             holdout_rate=tc.loo_rate, guarantee=tc.guarantee, params=deployed.to_params())

    # ---- holdout coverage of the soft tier (as before)
    hold = [eps[i] for i in hold_idx]
    sigma, mu = soft.scorer.sigma, soft.scorer.mu
    cov_all = cov_j = vcov_j = vcov_all = cov4 = None
    if hold:
        h = np.concatenate(hold)
        inside = (h >= lower) & (h <= upper)
        cov_all, cov_j = float(inside.all(axis=1).mean()), inside.mean(axis=0).tolist()
        cov4 = float(((np.abs(h - mu) <= 4.0 * sigma).all(axis=1)).mean())
        hd = [np.abs(np.diff(e, axis=0)) for e in hold if len(e) >= 2]
        if hd:
            hdd = np.concatenate(hd) <= max_delta
            vcov_j, vcov_all = hdd.mean(axis=0).tolist(), float(hdd.all(axis=1).mean())

    report = CalibrationReport(
        holdout_episodes=[int(i) for i in hold_idx], n_episodes=n, n_cal_episodes=int(n_cal),
        n_holdout_episodes=int(len(hold_idx)), n_fit_episodes=int(len(fit_idx)), n_rank_episodes=int(len(rank_idx)),
        n_frames=int(sum(len(e) for e in eps)), n_cal_frames=soft.n_fit_frames + soft.n_rank_frames,
        n_fit_frames=soft.n_fit_frames, n_rank_frames=soft.n_rank_frames,
        n_holdout_frames=int(sum(len(e) for e in hold)), alpha=float(alpha),
        q_hat=float(soft.q_hat) if math.isfinite(soft.q_hat) else None, q_rank=int(soft.q_rank),
        coverage_all=cov_all, coverage_per_joint=cov_j, velocity_coverage_per_joint=vcov_j,
        velocity_coverage_all=vcov_all, coverage_4sigma_all=cov4,
        width_ratio_vs_4sigma=((upper - lower) / (8.0 * sigma)).tolist(),
        envelope_clipped_joints=[int(j) for j in clipped], constant_joints=[int(j) for j in soft.constant.tolist()],
        velocity_percentile=float(velocity_percentile), seed=int(seed), cal_fraction=float(cal_fraction),
        fit_fraction=float(fit_fraction), joint_names=list(joint_names) if joint_names is not None else None,
        lower=lower.tolist(), upper=upper.tolist(), max_delta=max_delta.tolist(), warnings=warnings,
        beta=float(beta), state_key=state_key, soft_max_accel=max_accel.tolist(),
        hard_lower=hard.lower.tolist(), hard_upper=hard.upper.tolist(), hard_max_delta=hard.max_delta.tolist(),
        hard_max_accel=hard.max_accel.tolist(), hard_margin=float(hard_margin), hard_from_envelope=hard.from_envelope,
        touches={"hard": summarise_touches(hard_t), "soft": summarise_touches(soft_t)} if hard_t else {},
        alarm=alarm_info,
    )
    contract = Contract(
        lower=hard.lower, upper=hard.upper, max_delta=hard.max_delta, max_accel=hard.max_accel,
        joint_names=tuple(joint_names) if joint_names is not None else None, name=name,
        soft=SoftTier(lower, upper, max_delta, max_accel, alpha=float(alpha), scorer=soft.scorer),
        state_key=state_key, alarm=alarm, metadata={"calibration": _provenance(report)},
    )
    return contract, report


def _provenance(report: CalibrationReport) -> dict[str, Any]:
    """The report as contract metadata, without the per-episode maxima (they are in the report)."""
    d = report.to_dict()
    if d.get("alarm"):
        d["alarm"] = {k: v for k, v in d["alarm"].items() if k != "maxima"}
    return d
