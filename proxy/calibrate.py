"""Split-conformal calibration of a :class:`Contract` from demonstration episodes.

Procedure (``calibrate``), fixing the faults listed in algorithms.md §9.10-11:

1. **Episode-level split** (never frame-level: frames of one episode are strongly dependent).
   Episodes are permuted with ``np.random.default_rng(seed)``; the first ``round(cal_fraction·n)``
   are *calibration* episodes, the rest *holdout* (only used for the report's coverage numbers).
2. The calibration episodes are split again, by episode, into a **fitting** part (per-joint mean μ and
   population std σ) and a **ranking** part whose frames are scored. Fitting μ/σ and ranking scores on
   the same frames (the paper's code) makes the scores of those frames systematically small, so the
   quantile is biased low; with disjoint parts the scores of the ranking frames and of a new frame are
   exchangeable given μ/σ, which is what the split-conformal guarantee needs.
3. Nonconformity ``s(a) = max_j |a_j - μ_j| / σ_j`` (L∞ z-score). ``σ_j`` is floored at
   ``1e-6 · max(1, |μ_j|)``: a joint that never moves in the fitting episodes (e.g. an unused gripper)
   gets a near-zero width (its bounds pin it at μ_j) instead of a division by zero; such joints are
   listed in ``CalibrationReport.constant_joints``.
4. ``q̂`` = the ``k = ceil((n+1)(1-α))``-th smallest of the n ranking scores (finite-sample
   split-conformal quantile, no interpolation). If ``k > n`` the conformal bound is infinite: the
   envelope is used if given, else ``ValueError`` (too few ranking frames for this α).
5. Bounds ``μ ± q̂σ`` (one q̂ for all joints: the L∞ score's sublevel set is exactly that box),
   intersected with the optional hard ``envelope`` (e.g. MJCF joint limits), which a calibrated bound
   never exceeds.
6. Velocity limits per joint: the ``velocity_percentile`` (linear interpolation) of
   ``|a_t - a_{t-1}|`` over consecutive frames **within** every calibration episode (never across an
   episode boundary, never of shuffled frames). Floored at ``1e-9 · max(1, upper - lower)`` (a
   contract limit must be > 0; a joint that never moved gets an essentially-zero rate limit).

Guarantee and its limits: if episodes are i.i.d. and frames within an episode are exchangeable, a
new frame lies in the box with probability >= 1-α. Real demonstrations have temporally dependent
frames, so the frame-level guarantee is then approximate; the report's holdout coverage measures it.
Velocity limits are empirical percentiles, not conformal; their holdout coverage is reported too
(all-joint step coverage is typically well below the per-joint percentile when D is large).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from safecontract.proxy.contract import Contract

__all__ = ["calibrate", "ConformalScorer", "CalibrationReport", "conformal_quantile_index", "MAX_STORED_SCORES"]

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

    def to_dict(self) -> dict:
        """JSON-safe dict; at most ``MAX_STORED_SCORES`` scores (evenly spaced order statistics)."""
        scores, ranks = self.cal_scores, self.ranks
        if scores.size > MAX_STORED_SCORES:
            idx = np.unique(np.round(np.linspace(0, scores.size - 1, MAX_STORED_SCORES)).astype(np.int64))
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


@dataclass
class CalibrationReport:
    """What a calibration did and how well it covers held-out episodes.

    Coverages are fractions in [0, 1] on the holdout episodes, ``None`` when there is no holdout.
    ``coverage_all``: frames with every joint inside the contract bounds; ``coverage_per_joint``: per
    joint. ``velocity_coverage_per_joint``: consecutive within-episode deltas within the limit, per
    joint; ``velocity_coverage_all``: steps with every joint within its limit. ``coverage_4sigma_all``:
    the same for the μ ± 4σ box, for comparison. ``width_ratio_vs_4sigma``: per joint,
    (upper - lower) / (8σ) of the final (envelope-clipped) bounds. Joints are 0-based indices.
    """

    n_episodes: int
    n_cal_episodes: int
    n_holdout_episodes: int
    n_fit_episodes: int
    n_rank_episodes: int
    n_frames: int
    n_cal_frames: int
    n_fit_frames: int
    n_rank_frames: int
    n_holdout_frames: int
    alpha: float
    q_hat: float | None                  # None if infinite (envelope used)
    q_rank: int                          # k of the order statistic (1-based), may exceed n_rank_frames
    coverage_all: float | None
    coverage_per_joint: list[float] | None
    velocity_coverage_per_joint: list[float] | None
    velocity_coverage_all: float | None
    coverage_4sigma_all: float | None
    width_ratio_vs_4sigma: list[float]
    envelope_clipped_joints: list[int]
    constant_joints: list[int]
    velocity_percentile: float
    seed: int
    cal_fraction: float
    fit_fraction: float
    joint_names: list[str] | None = None
    lower: list[float] = field(default_factory=list)
    upper: list[float] = field(default_factory=list)
    max_delta: list[float] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    holdout_episodes: list[int] = field(default_factory=list)  # indices into the input episodes
    # Filled by `safecontract.proxy.guard.calibrate_contract`: the change detector replayed on the
    # holdout episodes, {"episodes", "alarmed", "rate"} (a measured per-episode false-alarm rate).
    detector_holdout: dict[str, Any] | None = None

    def to_dict(self) -> dict:
        """JSON-safe dict (builtins only)."""
        d = asdict(self)
        if d["q_hat"] is not None and not math.isfinite(d["q_hat"]):
            d["q_hat"] = None
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CalibrationReport:
        """Inverse of :meth:`to_dict`; unknown keys are rejected."""
        names = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown CalibrationReport keys {unknown}")
        try:
            return cls(**dict(d))
        except TypeError as exc:
            raise ValueError(f"malformed CalibrationReport: {exc}") from None

    def format_table(self) -> str:
        """Readable plain-text summary and per-joint table (for the CLI)."""

        def pct(x: float | None) -> str:
            return "   n/a" if x is None else f"{100.0 * x:6.2f}"

        q = "inf (envelope)" if self.q_hat is None else f"{self.q_hat:.4f}"
        lines = [
            f"episodes: {self.n_episodes} ({self.n_cal_episodes} calibration = {self.n_fit_episodes} fit + "
            f"{self.n_rank_episodes} rank, {self.n_holdout_episodes} holdout; seed {self.seed})",
            f"frames:   {self.n_frames} ({self.n_fit_frames} fit, {self.n_rank_frames} rank, "
            f"{self.n_holdout_frames} holdout)",
            f"alpha {self.alpha:g}: q_hat = {q} (order statistic {self.q_rank} of {self.n_rank_frames})",
            f"holdout coverage, all joints: bounds {pct(self.coverage_all)} %   4-sigma box "
            f"{pct(self.coverage_4sigma_all)} %   velocity (p{self.velocity_percentile:g}) "
            f"{pct(self.velocity_coverage_all)} %",
            "",
            f"{'joint':>12} {'lower':>12} {'upper':>12} {'max_delta':>11} {'cov %':>7} {'vcov %':>7} "
            f"{'w/4sig':>7}  notes",
        ]
        for j in range(len(self.lower)):
            name = self.joint_names[j] if self.joint_names else str(j)
            notes = []
            if j in self.envelope_clipped_joints:
                notes.append("envelope")
            if j in self.constant_joints:
                notes.append("constant")
            cov = None if self.coverage_per_joint is None else self.coverage_per_joint[j]
            vcov = None if self.velocity_coverage_per_joint is None else self.velocity_coverage_per_joint[j]
            lines.append(
                f"{name[:12]:>12} {self.lower[j]:12.5g} {self.upper[j]:12.5g} {self.max_delta[j]:11.4g} "
                f"{pct(cov):>7} {pct(vcov):>7} {self.width_ratio_vs_4sigma[j]:7.3f}  {','.join(notes)}"
            )
        if self.detector_holdout:
            dh = self.detector_holdout
            lines.append(
                f"change detector on holdout demos: {dh['alarmed']}/{dh['episodes']} episodes alarmed "
                f"(measured false-alarm rate {100 * dh['rate']:.0f} % per episode; the computed ARL assumes "
                "independent frames)"
            )
        for w in self.warnings:
            lines.append(f"warning: {w}")
        return "\n".join(lines)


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


def _split_count(n: int, fraction: float) -> int:
    return int(math.floor(n * fraction + 0.5))


def calibrate(
    episodes: Sequence[np.ndarray],
    *,
    alpha: float = 0.05,
    cal_fraction: float = 0.8,
    velocity_percentile: float = 99.0,
    seed: int = 0,
    envelope: tuple[np.ndarray, np.ndarray] | None = None,
    joint_names: Sequence[str] | None = None,
    name: str = "contract",
    fit_fraction: float = 0.5,
) -> tuple[Contract, CalibrationReport]:
    """Calibrate a contract from demonstration episodes (list of (T_i, D) arrays, env units).

    See the module docstring for the procedure. ``cal_fraction`` of the episodes (rounded, at least 2,
    at least one left for holdout unless ``cal_fraction == 1``) calibrate; ``fit_fraction`` of those
    (at least one each way) fit μ/σ, the rest rank scores. Needs >= 2 episodes (3 with a holdout).
    ``envelope``: optional hard (lower, upper) (D,) limits; ``None`` entries are not allowed, use ±inf.

    Returns the contract (``metadata["conformal"]`` = the scorer's dict, ``metadata["calibration"]``
    = the report's dict) and the :class:`CalibrationReport`.
    """
    eps = _validate_episodes(episodes)
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if not 0.0 < cal_fraction <= 1.0:
        raise ValueError(f"cal_fraction must be in (0, 1], got {cal_fraction!r}")
    if not 0.0 < fit_fraction < 1.0:
        raise ValueError(f"fit_fraction must be in (0, 1), got {fit_fraction!r}")
    if not 0.0 < velocity_percentile <= 100.0:
        raise ValueError(f"velocity_percentile must be in (0, 100], got {velocity_percentile!r}")
    n = len(eps)
    dim = eps[0].shape[1]
    want_holdout = cal_fraction < 1.0
    min_eps = 3 if want_holdout else 2
    if n < min_eps:
        raise ValueError(
            f"need at least {min_eps} episodes for an episode-level split (fit / rank"
            f"{' / holdout' if want_holdout else ''}), got {n}"
        )
    n_cal = min(max(_split_count(n, cal_fraction), 2), n - 1 if want_holdout else n)
    n_fit = min(max(_split_count(n_cal, fit_fraction), 1), n_cal - 1)

    env_lo = env_hi = None
    if envelope is not None:
        try:
            env_lo, env_hi = (np.asarray(e, dtype=np.float64) for e in envelope)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"envelope must be (lower, upper) numeric vectors: {exc}") from None
        if env_lo.shape != (dim,) or env_hi.shape != (dim,):
            raise ValueError(f"envelope vectors must have shape ({dim},), got {env_lo.shape} and {env_hi.shape}")
        if np.isnan(env_lo).any() or np.isnan(env_hi).any() or (env_lo > env_hi).any():
            raise ValueError("envelope must be NaN-free with lower <= upper")

    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    cal_idx, hold_idx = order[:n_cal], order[n_cal:]
    fit_idx, rank_idx = cal_idx[:n_fit], cal_idx[n_fit:]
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
    warnings: list[str] = []

    lower = mu - q_hat * sigma
    upper = mu + q_hat * sigma
    if not math.isfinite(q_hat):
        if env_lo is None or not (np.isfinite(env_lo).all() and np.isfinite(env_hi).all()):
            raise ValueError(
                f"too few ranking frames for alpha={alpha}: the conformal quantile needs "
                f"ceil((n+1)(1-alpha)) = {k} <= n = {scorer.n_cal}; give more demonstrations, a larger alpha, "
                "or a finite envelope to fall back to"
            )
        warnings.append(f"conformal quantile is infinite ({scorer.n_cal} ranking frames, alpha={alpha}); "
                        "bounds are the envelope")
    clipped: list[int] = []
    if env_lo is not None:
        clipped = np.flatnonzero((lower < env_lo) | (upper > env_hi)).tolist()
        lower = np.maximum(lower, env_lo)
        upper = np.minimum(upper, env_hi)
        outside = np.flatnonzero(lower > upper)
        if outside.size:
            raise ValueError(f"calibrated bounds lie entirely outside the envelope at joints {outside.tolist()}: "
                             "the demonstrations and the envelope disagree (units? joint order?)")
    if constant.size:
        warnings.append(f"joints {constant.tolist()} never move in the fitting episodes; their bounds pin them")

    deltas = [np.abs(np.diff(eps[i], axis=0)) for i in cal_idx if len(eps[i]) >= 2]
    if not deltas:
        raise ValueError("velocity limits need calibration episodes with at least 2 frames")
    all_d = np.concatenate(deltas)
    max_delta = np.percentile(all_d, velocity_percentile, axis=0)
    max_delta = np.maximum(max_delta, 1e-9 * np.maximum(1.0, upper - lower))

    # ---- holdout evaluation
    hold = [eps[i] for i in hold_idx]
    cov_all = cov_j = vcov_j = vcov_all = cov4 = None
    if hold:
        h = np.concatenate(hold)
        inside = (h >= lower) & (h <= upper)
        cov_all = float(inside.all(axis=1).mean())
        cov_j = inside.mean(axis=0).tolist()
        cov4 = float(((np.abs(h - mu) <= 4.0 * sigma).all(axis=1)).mean())
        hd = [np.abs(np.diff(e, axis=0)) for e in hold if len(e) >= 2]
        if hd:
            hdd = np.concatenate(hd) <= max_delta
            vcov_j = hdd.mean(axis=0).tolist()
            vcov_all = float(hdd.all(axis=1).mean())

    report = CalibrationReport(
        holdout_episodes=[int(i) for i in hold_idx],
        n_episodes=n,
        n_cal_episodes=int(n_cal),
        n_holdout_episodes=int(len(hold_idx)),
        n_fit_episodes=int(len(fit_idx)),
        n_rank_episodes=int(len(rank_idx)),
        n_frames=int(sum(len(e) for e in eps)),
        n_cal_frames=int(len(fit) + len(rank)),
        n_fit_frames=int(len(fit)),
        n_rank_frames=int(len(rank)),
        n_holdout_frames=int(sum(len(e) for e in hold)),
        alpha=float(alpha),
        q_hat=float(q_hat) if math.isfinite(q_hat) else None,
        q_rank=int(k),
        coverage_all=cov_all,
        coverage_per_joint=cov_j,
        velocity_coverage_per_joint=vcov_j,
        velocity_coverage_all=vcov_all,
        coverage_4sigma_all=cov4,
        width_ratio_vs_4sigma=((upper - lower) / (8.0 * sigma)).tolist(),
        envelope_clipped_joints=[int(j) for j in clipped],
        constant_joints=[int(j) for j in constant.tolist()],
        velocity_percentile=float(velocity_percentile),
        seed=int(seed),
        cal_fraction=float(cal_fraction),
        fit_fraction=float(fit_fraction),
        joint_names=list(joint_names) if joint_names is not None else None,
        lower=lower.tolist(),
        upper=upper.tolist(),
        max_delta=max_delta.tolist(),
        warnings=warnings,
    )
    contract = Contract(
        lower=lower,
        upper=upper,
        max_delta=max_delta,
        joint_names=tuple(joint_names) if joint_names is not None else None,
        name=name,
        metadata={"conformal": scorer.to_dict(), "calibration": report.to_dict()},
    )
    return contract, report
