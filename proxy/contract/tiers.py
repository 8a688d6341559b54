"""The parts of a schema-v2 contract beyond its hard limits: the soft tier and the alarm calibration.

``SoftTier`` is **monitored only**: its box, velocity and acceleration limits and its conformal
scorer drive p-values, violations-as-signals, the monitors and the alarm, and never change an
action. ``AlarmCalibration`` records how the alarm threshold was obtained and what it promises.
Also the per-joint vector validation every tier shares.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from safecontract.proxy.contract.conformal import ConformalScorer

__all__ = ["ALARM_KINDS", "AlarmCalibration", "SoftTier", "as_vector", "limit_to_json"]

#: Alarm statistics a contract may name (see ``safecontract.proxy.alarm.episode_alarm``):
#: ``episode_cusum`` = soft-tier evidence CUSUM, threshold calibrated on held-out episodes (default);
#: ``bernoulli_llr_cusum`` = LLR CUSUM on p-value exceedances, threshold from a computed ARL (per frame);
#: ``paper_cusum`` = the founding paper's CUSUM. The last two are kept for comparison.
ALARM_KINDS: tuple[str, ...] = ("episode_cusum", "bernoulli_llr_cusum", "paper_cusum")


def as_vector(name: str, value: Any, dim: int | None, *, allow_inf: bool) -> np.ndarray:
    """Validate one per-joint vector and return a read-only float64 (D,) copy.

    ``None`` entries of a list mean "no limit" (``inf``) and are accepted only with ``allow_inf``.
    """
    if isinstance(value, (str, bytes)):
        raise ValueError(f"contract field {name!r} must be a list of numbers, got a string")
    try:
        if allow_inf and isinstance(value, (list, tuple)):
            value = [math.inf if v is None else v for v in value]
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"contract field {name!r} is not a numeric vector: {exc}") from None
    if arr.dtype == object or arr.dtype.kind not in "iuf":
        raise ValueError(f"contract field {name!r} must be real numbers, got dtype {arr.dtype}")
    arr = np.array(arr, dtype=np.float64)  # copy: never alias caller memory
    if arr.ndim != 1:
        raise ValueError(f"contract field {name!r} must be 1-D (one value per joint), got shape {arr.shape}")
    if dim is not None and arr.shape[0] != dim:
        raise ValueError(f"contract field {name!r} has {arr.shape[0]} joints, expected {dim}")
    if np.isnan(arr).any():
        raise ValueError(f"contract field {name!r} contains NaN at joints {np.flatnonzero(np.isnan(arr)).tolist()}")
    if not allow_inf and not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr)).tolist()
        raise ValueError(f"contract field {name!r} must be finite, bad joints {bad}")
    arr.setflags(write=False)
    return arr


def check_positive(name: str, arr: np.ndarray) -> None:
    """Rate limits must be > 0 (``inf`` = none)."""
    bad = np.flatnonzero(~(arr > 0))
    if bad.size:
        raise ValueError(f"contract field {name!r} must be > 0 (use inf / null for no limit); "
                         f"bad joints {bad.tolist()}")


def limit_to_json(arr: np.ndarray | None) -> list[float | None] | None:
    """A rate limit as JSON: ``inf`` becomes ``null`` (strict JSON has no infinity)."""
    if arr is None:
        return None
    return [float(v) if math.isfinite(v) else None for v in arr.tolist()]


def _check_keys(where: str, d: Mapping[str, Any], allowed: frozenset[str], required: Sequence[str]) -> None:
    if not isinstance(d, Mapping):
        raise ValueError(f"contract {where!r} must be a JSON object or null, got {type(d).__name__}")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ValueError(f"unknown contract {where} keys {unknown}; allowed: {sorted(allowed)}")
    for key in required:
        if key not in d:
            raise ValueError(f"contract {where} is missing required key {key!r}")


def _prob(where: str, value: Any, *, open_interval: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where} must be a number, got {value!r}")
    v = float(value)
    if not (0.0 < v < 1.0 if open_interval else 0.0 <= v <= 1.0):
        raise ValueError(f"{where} must be in {'(0, 1)' if open_interval else '[0, 1]'}, got {v}")
    return v


@dataclass(frozen=True, eq=False)
class SoftTier:
    """Monitored-only limits, env units: ``lower``/``upper`` (D,) finite (the α-conformal box),
    ``max_delta`` (D,) per-step velocity (``inf`` = none), optional ``max_accel`` (D,) per-step²,
    ``alpha`` (miscoverage the box was calibrated at, None if not conformal) and the conformal
    ``scorer`` (p-values). Exceeding any of them is a signal, never a correction.
    """

    lower: np.ndarray
    upper: np.ndarray
    max_delta: np.ndarray
    max_accel: np.ndarray | None = None
    alpha: float | None = None
    scorer: ConformalScorer | None = None

    def __post_init__(self) -> None:
        lower = as_vector("soft.lower", self.lower, None, allow_inf=False)
        dim = lower.shape[0]
        upper = as_vector("soft.upper", self.upper, dim, allow_inf=False)
        bad = np.flatnonzero(lower > upper)
        if bad.size:
            raise ValueError(f"contract soft.lower > soft.upper at joints {bad.tolist()}")
        max_delta = as_vector("soft.max_delta", self.max_delta, dim, allow_inf=True)
        check_positive("soft.max_delta", max_delta)
        max_accel = None
        if self.max_accel is not None:
            max_accel = as_vector("soft.max_accel", self.max_accel, dim, allow_inf=True)
            check_positive("soft.max_accel", max_accel)
            max_accel = None if np.isinf(max_accel).all() else max_accel
        alpha = None if self.alpha is None else _prob("contract soft.alpha", self.alpha)
        if self.scorer is not None:
            if not isinstance(self.scorer, ConformalScorer):
                raise ValueError("contract soft.scorer must be a ConformalScorer")
            if self.scorer.dim != dim:
                raise ValueError(f"contract soft conformal scorer has {self.scorer.dim} joints, expected {dim}")
        for key, value in (("lower", lower), ("upper", upper), ("max_delta", max_delta), ("max_accel", max_accel),
                           ("alpha", alpha)):
            object.__setattr__(self, key, value)

    @property
    def dim(self) -> int:
        return int(self.lower.shape[0])

    def exceedances(self, tail: np.ndarray, steps: np.ndarray) -> dict[str, int]:
        """Steps (K, D) beyond this tier, per kind (bounds, velocity, acceleration; kinds with 0 are
        left out); ``tail``: the (<= 2, D) steps before them (differences across chunk boundaries)."""
        k = steps.shape[0]
        ext = np.concatenate((tail, steps)) if tail.size and tail.shape[1:] == steps.shape[1:] else steps
        out = {"bounds": int(((steps < self.lower) | (steps > self.upper)).any(axis=1).sum())}
        d1 = np.diff(ext, axis=0)
        out["velocity"] = int((np.abs(d1[max(0, d1.shape[0] - k):]) > self.max_delta).any(axis=1).sum())
        if self.max_accel is not None and ext.shape[0] >= 3:
            d2 = np.diff(ext, n=2, axis=0)
            out["acceleration"] = int((np.abs(d2[max(0, d2.shape[0] - k):]) > self.max_accel).any(axis=1).sum())
        return {kind: n for kind, n in out.items() if n}

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe (``null`` in a rate limit = none; ``conformal`` = the scorer's dict or null)."""
        return {
            "lower": [float(v) for v in self.lower.tolist()],
            "upper": [float(v) for v in self.upper.tolist()],
            "max_delta": limit_to_json(self.max_delta),
            "max_accel": limit_to_json(self.max_accel),
            "alpha": self.alpha,
            "conformal": None if self.scorer is None else self.scorer.to_dict(),
        }

    _KEYS = frozenset({"lower", "upper", "max_delta", "max_accel", "alpha", "conformal"})

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SoftTier:
        """Inverse of :meth:`to_dict`; unknown keys are rejected."""
        _check_keys("soft", d, cls._KEYS, ("lower", "upper", "max_delta"))
        conformal = d.get("conformal")
        return cls(lower=d["lower"], upper=d["upper"], max_delta=d["max_delta"], max_accel=d.get("max_accel"),
                   alpha=d.get("alpha"), scorer=None if conformal is None else ConformalScorer.from_dict(conformal))


@dataclass(frozen=True)
class AlarmCalibration:
    """How the alarm threshold was set, and what it promises.

    ``kind``: one of ``ALARM_KINDS``. ``threshold``: alarm when the statistic exceeds it (statistic
    units; ``None`` = infinite, the alarm never fires: too few episodes for the guarantee).
    ``beta``: target P(a new nominal episode alarms). ``n_episodes``: held-out episodes the threshold
    rests on. ``holdout_rate``: measured fraction of them that alarmed (cross-fitted), None if none.
    ``guarantee``: the bound actually achieved, 1 − k/(n+1) for the k-th of n maxima (<= beta when
    n >= 1/beta − 1; larger when there were too few episodes). ``params``: the statistic's
    parameters (JSON-safe), read by ``safecontract.proxy.alarm.episode_alarm``.
    """

    kind: str = "episode_cusum"
    threshold: float | None = None
    beta: float = 0.05
    n_episodes: int = 0
    holdout_rate: float | None = None
    guarantee: float | None = None
    params: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ALARM_KINDS:
            raise ValueError(f"unknown alarm kind {self.kind!r}; choose one of {', '.join(ALARM_KINDS)}")
        if self.threshold is not None:
            t = self.threshold
            if isinstance(t, bool) or not isinstance(t, (int, float)) or math.isnan(t) or t < 0:
                raise ValueError(f"contract alarm.threshold must be a number >= 0 or null, got {t!r}")
            object.__setattr__(self, "threshold", None if math.isinf(t) else float(t))
        object.__setattr__(self, "beta", _prob("contract alarm.beta", self.beta))
        n = self.n_episodes
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"contract alarm.n_episodes must be an integer >= 0, got {n!r}")
        object.__setattr__(self, "n_episodes", int(n))
        if self.holdout_rate is not None:
            object.__setattr__(self, "holdout_rate",
                               _prob("contract alarm.holdout_rate", self.holdout_rate, open_interval=False))
        if self.guarantee is not None:
            object.__setattr__(self, "guarantee",
                               _prob("contract alarm.guarantee", self.guarantee, open_interval=False))
        if self.params is not None and not isinstance(self.params, Mapping):
            raise ValueError("contract alarm.params must be an object or null")
        object.__setattr__(self, "params", dict(self.params or {}))

    @property
    def min_episodes(self) -> int:
        """Fewest held-out episodes for which the conformal threshold is finite: ceil(1/β) - 1."""
        return max(1, math.ceil(1.0 / self.beta - 1e-9) - 1)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "threshold": self.threshold, "beta": self.beta, "n_episodes": self.n_episodes,
                "holdout_rate": self.holdout_rate, "guarantee": self.guarantee, "params": dict(self.params or {})}

    _KEYS = frozenset({"kind", "threshold", "beta", "n_episodes", "holdout_rate", "guarantee", "params"})

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AlarmCalibration:
        """Inverse of :meth:`to_dict`; unknown keys are rejected."""
        _check_keys("alarm", d, cls._KEYS, ("kind", "beta"))
        return cls(kind=d["kind"], threshold=d.get("threshold"), beta=d["beta"], n_episodes=d.get("n_episodes", 0),
                   holdout_rate=d.get("holdout_rate"), guarantee=d.get("guarantee"), params=d.get("params"))
