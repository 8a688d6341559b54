"""The episode-calibrated alarm: a CUSUM of soft-tier evidence whose threshold rests on whole episodes.

Why: frames within an episode are strongly dependent, so a threshold from a per-frame run length
(the computed ARL of ``detect.BernoulliCUSUM``) says nothing about how many *episodes* alarm. Here
the threshold is a conformal quantile of the statistic's maximum over held-out demonstration
episodes, which bounds P(a new nominal episode alarms) by β under exchangeable episodes.

Per executed raw step t the guard computes four nonconformity scores (env units, causal: only
steps <= t of the episode):

``position``      L∞ z-score of a_t with the soft tier's conformal scorer;
``velocity``      max_j |Δa_t,j| / soft.max_delta_j                         (t >= 1);
``acceleration``  max_j |Δ²a_t,j| / soft.max_accel_j                        (t >= 2);
``stall``         length of the current run of steps with ‖Δa‖₂ < τ (τ: a quarter of the demos'
                  median step), so a freeze scores higher every step it lasts (t >= 1);
``hard``          1 if the raw step breaks the HARD tier (bounds, velocity, acceleration), else 0.

Each of the first four becomes a conformal p-value against the same score over nominal frames
(ties count for the step, so an at-rest or compliant step has p = 1), and the step's evidence is
``e_t = Σ_f w_f · (−log p_f,t) + H · hard_t``. A p-value saturates at 1/(n+1) however far out the
step is; the hard term (H = ``HARD_EVIDENCE_STEPS`` steps' worth of the largest possible p-value
evidence) makes a raw action beyond the hard tier, which demonstrations essentially never produce
(calibration measures it), count as a fault at once. It is part of the replays too, so the
threshold accounts for the rare demonstration that does touch the hard tier. The statistic is the one-sided CUSUM
``S_t = max(0, S_{t−1} + e_t − k)`` (k: the drift, fitted so nominal frames pull S down), reset to 0
after an alarm; an alarm fires when ``S_t > threshold``. Small soft-tier exceedances that come and
go (a nominal turn) decay; sustained ones (noise, freezes, stale chunks, jumps) accumulate.

Threshold (``calibrate_threshold``): given the maxima M_1..M_n of S over n held-out episodes, the
``k = ceil((n+1)(1−β))``-th smallest (split-conformal over episodes). For a new episode whose
statistic is computed with the same fitted model and which is exchangeable with the n,
P(M_new > threshold) <= 1 − k/(n+1) <= β. If n < 1/β − 1 then k > n: no finite threshold has the
guarantee; the largest maximum is used and the achieved bound 1/(n+1) is reported instead.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safecontract.proxy.contract.conformal import ConformalScorer, conformal_quantile_index

__all__ = [
    "DEFAULT_WEIGHTS",
    "FEATURES",
    "EpisodeAlarm",
    "EvidenceModel",
    "ThresholdCalibration",
    "calibrate_threshold",
    "episode_maximum",
    "statistic_path",
]

FEATURES: tuple[str, ...] = ("position", "velocity", "acceleration", "stall")
#: Feature weights w_f. Position is down-weighted: a nominal episode can sit in the tail of the
#: workspace for a long time (its p-values are then small for many steps in a row), while a fault
#: shows up in the motion (velocity, acceleration, stall) at any position.
DEFAULT_WEIGHTS: Mapping[str, float] = {"position": 0.25, "velocity": 1.0, "acceleration": 1.0, "stall": 1.0}
#: Scores kept per feature scorer in a stored contract (p-value resolution ~1/1024 is plenty here).
STORED_SCORES = 1024
#: A raw step beyond the hard tier adds as much evidence as this many maximally unusual steps.
HARD_EVIDENCE_STEPS = 4.0


def _stall_runs(still: np.ndarray, run0: int) -> np.ndarray:
    """(n,) run length at each step of consecutive ``still`` steps, continuing a carried run ``run0``."""
    n = still.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    idx = np.arange(n)
    last_move = np.maximum.accumulate(np.where(still, -1, idx))
    return np.where(still, np.where(last_move >= 0, idx - last_move, run0 + idx + 1), 0).astype(np.int64)


@dataclass(frozen=True, eq=False)
class EvidenceModel:
    """Fitted per-feature scales and nominal score distributions (see module docstring).

    ``position``: the soft tier's scorer (None: no position feature). ``velocity`` /
    ``acceleration``: scorers with mu = 0 and sigma = the soft limits, calibration scores = the
    nominal frames' scores. ``stall``: a 1-D scorer over nominal run lengths. ``stall_threshold`` τ
    (units/step), ``drift`` k (evidence units/step), ``weights`` per feature. ``hard``: any object
    with the hard tier's ``lower``, ``upper``, ``max_delta``, ``max_accel`` (D,) arrays (a Contract;
    None: no hard term); ``hard_evidence`` H.
    """

    position: ConformalScorer | None
    velocity: ConformalScorer
    acceleration: ConformalScorer
    stall: ConformalScorer
    stall_threshold: float
    drift: float
    weights: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
    hard: Any = None
    hard_evidence: float = 0.0

    @property
    def dim(self) -> int:
        return self.velocity.dim

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, episodes: Sequence[np.ndarray], *, position: ConformalScorer | None, max_delta: np.ndarray,
            max_accel: np.ndarray, hard: Any = None, weights: Mapping[str, float] | None = None,
            drift_quantile: float = 0.9) -> EvidenceModel:
        """Fit from nominal episodes ((T_i, D) float64, env units) and the soft tier's limits.

        The drift k is the ``drift_quantile`` of the per-step evidence over these frames: S then
        moves down on 90 % of nominal steps, and only runs of unusual steps push it up.
        """
        w = dict(DEFAULT_WEIGHTS if weights is None else weights)
        unknown = set(w) - set(FEATURES)
        if unknown:
            raise ValueError(f"unknown alarm feature weights {sorted(unknown)}; features are {FEATURES}")
        moves = [np.linalg.norm(np.diff(e, axis=0), axis=1) for e in episodes if len(e) >= 2]
        move = np.concatenate(moves) if moves else np.zeros(0)
        move = move[move > 0]
        tau = float(0.25 * np.median(move)) if move.size else 0.0
        dim = episodes[0].shape[1]
        scale_v = np.where(np.isfinite(max_delta), max_delta, 1.0)
        scale_a = np.where(np.isfinite(max_accel), max_accel, 1.0)
        raw = _Scores(position, scale_v, scale_a, tau, hard)
        parts = [raw.episode(e) for e in episodes]
        cols = {f: np.concatenate([p[f] for p in parts]) for f in FEATURES}
        zero, one = np.zeros(1), np.ones(1)
        model = cls(position=position,
                    velocity=ConformalScorer(np.zeros(dim), scale_v, _nonempty(cols["velocity"])),
                    acceleration=ConformalScorer(np.zeros(dim), scale_a, _nonempty(cols["acceleration"])),
                    stall=ConformalScorer(zero, one, _nonempty(cols["stall"])),
                    stall_threshold=tau, drift=0.0, weights=w, hard=hard)
        n_max = max(model.velocity.n_cal, model.acceleration.n_cal, model.stall.n_cal,
                    model.position.n_cal if position is not None else 0)
        object.__setattr__(model, "hard_evidence", HARD_EVIDENCE_STEPS * sum(w.values()) * math.log(n_max + 1.0))
        ev = np.concatenate([model.evidence_of(p) for p in parts])
        drift = float(np.quantile(ev, drift_quantile)) if ev.size else 0.0
        object.__setattr__(model, "drift", max(drift, 1e-6))
        return model

    # ------------------------------------------------------------------ evidence
    def evidence_of(self, scores: Mapping[str, np.ndarray]) -> np.ndarray:
        """(n,) evidence e_t from per-feature raw scores (n,) each (see module docstring)."""
        n = scores["velocity"].size
        e = np.zeros(n)
        for f, scorer in (("position", self.position), ("velocity", self.velocity),
                          ("acceleration", self.acceleration), ("stall", self.stall)):
            w = float(self.weights.get(f, 0.0))
            if w == 0.0 or scorer is None:
                continue
            e += w * -np.log(scorer.p_values_from_scores(scores[f]))
        if self.hard_evidence:
            e += self.hard_evidence * scores["hard"]
        return e

    # ------------------------------------------------------------------ storage
    def to_params(self) -> dict[str, Any]:
        """JSON-safe parameters (the position scorer is the soft tier's and is not repeated)."""
        return {"features": list(FEATURES), "weights": dict(self.weights), "drift": self.drift,
                "stall_threshold": self.stall_threshold, "hard_evidence": self.hard_evidence,
                "velocity": self.velocity.to_dict(max_scores=STORED_SCORES),
                "acceleration": self.acceleration.to_dict(max_scores=STORED_SCORES),
                "stall": self.stall.to_dict(max_scores=STORED_SCORES)}

    @classmethod
    def from_params(cls, d: Mapping[str, Any], position: ConformalScorer | None, hard: Any = None) -> EvidenceModel:
        """Inverse of :meth:`to_params` (``hard``: the contract's hard tier); ValueError on a malformed document."""
        try:
            weights = {str(k): float(v) for k, v in dict(d["weights"]).items()}
            if set(weights) - set(FEATURES):
                raise ValueError(f"unknown features {sorted(set(weights) - set(FEATURES))}")
            drift, tau, h_ev = float(d["drift"]), float(d["stall_threshold"]), float(d.get("hard_evidence", 0.0))
            if not (math.isfinite(drift) and drift > 0 and math.isfinite(tau) and tau >= 0
                    and math.isfinite(h_ev) and h_ev >= 0):
                raise ValueError("drift must be > 0, stall_threshold and hard_evidence >= 0")
            return cls(position=position, velocity=ConformalScorer.from_dict(d["velocity"]),
                       acceleration=ConformalScorer.from_dict(d["acceleration"]),
                       stall=ConformalScorer.from_dict(d["stall"]), stall_threshold=tau, drift=drift,
                       weights=weights, hard=hard, hard_evidence=h_ev)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"contract alarm.params are malformed: {exc}") from None


def _nonempty(a: np.ndarray) -> np.ndarray:
    return a if a.size else np.zeros(1)


class _Scores:
    """Raw per-step scores of an action stream, causal, with an optional carried tail (streaming)."""

    def __init__(self, position: ConformalScorer | None, scale_v: np.ndarray, scale_a: np.ndarray,
                 tau: float, hard: Any = None) -> None:
        self.position, self.scale_v, self.scale_a, self.tau, self.hard = position, scale_v, scale_a, tau, hard

    def chunk(self, tail: np.ndarray, run0: int, new: np.ndarray) -> tuple[dict[str, np.ndarray], int]:
        """Scores of the ``new`` (K, D) steps given the last <= 2 earlier steps ``tail``; returns the
        scores and the stall run length after the chunk."""
        k = new.shape[0]
        m = tail.shape[0]
        ext = np.concatenate((tail, new)) if m else new
        out: dict[str, np.ndarray] = {}
        out["position"] = (self.position.scores(new) if self.position is not None else np.zeros(k))
        vel = np.zeros(k)
        acc = np.zeros(k)
        d1 = np.diff(ext, axis=0)                              # row r belongs to ext index r + 1
        first_v = max(0, 1 - m)                                # new steps that have a predecessor
        if d1.shape[0]:
            vel[first_v:] = (np.abs(d1[d1.shape[0] - (k - first_v):]) / self.scale_v).max(axis=1)
        d2 = np.diff(ext, n=2, axis=0) if ext.shape[0] >= 3 else np.zeros((0, new.shape[1]))
        first_a = max(0, 2 - m)
        if d2.shape[0] and k - first_a > 0:
            acc[first_a:] = (np.abs(d2[d2.shape[0] - (k - first_a):]) / self.scale_a).max(axis=1)
        runs = np.zeros(k, dtype=np.int64)
        if k - first_v > 0:
            moved = np.sqrt(np.einsum("ij,ij->i", d1[d1.shape[0] - (k - first_v):], d1[d1.shape[0] - (k - first_v):]))
            runs[first_v:] = _stall_runs(moved < self.tau, run0)
        out["velocity"], out["acceleration"], out["stall"] = vel, acc, runs.astype(np.float64)
        out["hard"] = self._hard(ext, new, m)
        run_after = int(runs[-1]) if k - first_v > 0 else run0
        return out, run_after

    def _hard(self, ext: np.ndarray, new: np.ndarray, m: int) -> np.ndarray:
        """(K,) 1.0 where a new step breaks the hard tier (strictly beyond a limit), else 0.0."""
        k = new.shape[0]
        if self.hard is None:
            return np.zeros(k)
        h = self.hard
        bad = ((new < h.lower) | (new > h.upper)).any(axis=1)
        d1 = np.diff(ext, axis=0)
        first_v = max(0, 1 - m)
        if k - first_v > 0:
            bad[first_v:] |= (np.abs(d1[d1.shape[0] - (k - first_v):]) > h.max_delta).any(axis=1)
        first_a = max(0, 2 - m)
        if h.max_accel is not None and ext.shape[0] >= 3 and k - first_a > 0:
            d2 = np.diff(ext, n=2, axis=0)
            bad[first_a:] |= (np.abs(d2[d2.shape[0] - (k - first_a):]) > h.max_accel).any(axis=1)
        return bad.astype(np.float64)

    def episode(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Scores of a whole episode (T, D) from its first step."""
        return self.chunk(np.empty((0, actions.shape[1])), 0, actions)[0]


class EpisodeAlarm:
    """The streaming statistic of one session: feed the raw executed steps chunk by chunk.

    ``threshold`` None = never alarm (statistic still computed, e.g. for calibration replays).
    Chunking never changes the result: every step's evidence depends only on the steps before it.
    """

    kind = "episode_cusum"

    def __init__(self, model: EvidenceModel, threshold: float | None) -> None:
        self.model = model
        self.threshold = threshold
        v, a = model.velocity.sigma, model.acceleration.sigma
        self._scores = _Scores(model.position, v, a, model.stall_threshold, model.hard)
        self.reset()

    def reset(self) -> None:
        """New episode: statistic 0, no history."""
        self._s = 0.0
        self._tail = np.empty((0, self.model.dim))
        self._run = 0
        self.n_alarms = 0
        self.n_steps = 0
        self.maximum = 0.0
        self.alarm_steps: list[int] = []

    @property
    def statistic(self) -> float:
        return self._s

    def update(self, actions: np.ndarray) -> bool:
        """Add raw executed steps (K, D), finite float; True if an alarm fired in them."""
        new = np.asarray(actions, dtype=np.float64)
        if new.shape[0] == 0:
            return False
        scores, self._run = self._scores.chunk(self._tail, self._run, new)
        ev = (self.model.evidence_of(scores) - self.model.drift).tolist()
        ext = np.concatenate((self._tail, new)) if self._tail.shape[0] else new
        self._tail = ext[-2:].copy()
        s, h, fired, mx = self._s, self.threshold, False, self.maximum
        for i, x in enumerate(ev):  # sequential by nature (max(0, ·) and reset on alarm); chunks are short
            s = s + x if s + x > 0.0 else 0.0
            if s > mx:
                mx = s
            if h is not None and s > h:
                fired = True
                self.n_alarms += 1
                self.alarm_steps.append(self.n_steps + i)
                s = 0.0
        self._s, self.maximum = s, mx
        self.n_steps += new.shape[0]
        return fired

    def summary(self) -> dict[str, Any]:
        return {"kind": self.kind, "statistic": self._s, "threshold": self.threshold, "n_alarms": self.n_alarms,
                "maximum": self.maximum}


def statistic_path(model: EvidenceModel, episode: np.ndarray) -> np.ndarray:
    """(T,) S_t over one episode (T, D) with no alarm resets (for plots and per-frame comparisons)."""
    a = np.asarray(episode, dtype=np.float64)
    scores = _Scores(model.position, model.velocity.sigma, model.acceleration.sigma, model.stall_threshold,
                     model.hard).episode(a)
    out = np.empty(a.shape[0])
    s = 0.0
    for i, x in enumerate((model.evidence_of(scores) - model.drift).tolist()):
        s = s + x if s + x > 0.0 else 0.0
        out[i] = s
    return out


def episode_maximum(model: EvidenceModel, episode: np.ndarray) -> float:
    """max_t S_t over one episode (T, D) with no alarm resets: the calibration statistic."""
    alarm = EpisodeAlarm(model, None)
    alarm.update(np.asarray(episode, dtype=np.float64))
    return alarm.maximum


@dataclass(frozen=True)
class ThresholdCalibration:
    """Result of :func:`calibrate_threshold` (all numbers over the n held-out episode maxima)."""

    threshold: float | None      # None: no maxima at all
    beta: float
    n_episodes: int
    rank: int                    # k of the order statistic used (1-based, <= n)
    guarantee: float             # 1 - k/(n+1): the bound P(new nominal episode alarms) <= guarantee
    enough: bool                 # n >= 1/beta - 1, i.e. guarantee <= beta
    loo_rate: float | None       # leave-one-out rate: each maximum against the others' threshold


def calibrate_threshold(maxima: Sequence[float], beta: float) -> ThresholdCalibration:
    """The conformal threshold over episode maxima (module docstring), and a leave-one-out check."""
    m = np.sort(np.asarray(maxima, dtype=np.float64))
    n = int(m.size)
    if n == 0:
        return ThresholdCalibration(None, beta, 0, 0, 1.0, False, None)
    k = conformal_quantile_index(n, beta)
    enough = k <= n
    k = min(k, n)
    thr = float(m[k - 1])
    loo = None
    if n >= 2:
        # Leave one out: the threshold of the other n-1 maxima, then is the left-out one above it?
        k1 = min(conformal_quantile_index(n - 1, beta), n - 1)
        hits = 0
        for i in range(n):
            others = np.delete(m, i)
            hits += int(m[i] > others[k1 - 1])
        loo = hits / n
    return ThresholdCalibration(thr, beta, n, k, 1.0 - k / (n + 1.0), enough, loo)
