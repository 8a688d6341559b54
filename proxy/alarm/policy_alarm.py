"""The alarm calibrated on a policy's own rollouts, as the guard runs it, and the calibration that makes it.

A contract carries it in ``metadata["policy_alarm"]`` (JSON, :class:`PolicyAlarm`): which monitor raises it,
every monitor's threshold (a conformal quantile of the calibration rollouts' per-episode maxima at β,
``policy_calibration.calibrate_policy``), what the thresholds rest on (the policy's successes, or all its
in-distribution rollouts when the successes are too few, with its warning), and the policy it was calibrated
for. The fitted families' parameters go beside it in ``metadata["monitor_params"]``. A contract without it keeps
the demonstration-calibrated alarm (``contract.alarm``); with it, the guard's alarm is the policy alarm (the
other statistics are still computed and reported).

Streaming (:class:`PolicyMonitorAlarm`): the chosen monitor's value after each chunk; the alarm fires on the
first chunk whose value exceeds the threshold strictly (the per-episode maximum is what was calibrated, so a
second crossing adds nothing: once per episode).

Calibration (:func:`calibrate_policy_alarm`): fitted families are fitted on the calibration rollouts themselves,
*cross-fitted* over ``folds`` folds (each fold's traces from params fitted on the other folds; the thresholds rest
on those out-of-fold traces; the params stored are fitted on every rollout): a model fitted on more rollouts is
at least as close to a new one, so the thresholds err on the quiet side.

Guard core: numpy only, no I/O.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safecontract.proxy.alarm.policy_calibration import (
    CALIBRATED_ON,
    FALLBACKS,
    EpisodeTrace,
    PolicyCalibration,
    calibrate_policy,
    monitor_traces,
)
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.monitors.base import ChunkView, families
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.reports import json_float

__all__ = [
    "DEFAULT_FOLDS",
    "DEFAULT_MONITOR",
    "KIND",
    "METADATA_KEY",
    "PolicyAlarm",
    "PolicyMonitorAlarm",
    "calibrate_policy_alarm",
    "cross_fitted_traces",
    "fit_families",
    "with_policy_alarm",
]

#: The detector kind of the policy alarm (``DetectorConfig.kind``).
KIND = "policy_monitor"
#: Where a contract carries it.
METADATA_KEY = "policy_alarm"
#: The monitor that raises it unless told otherwise: the strongest signal of the study
#: (docs/results/failure-prediction/): the dynamics residual.
DEFAULT_MONITOR = "dynamics_residual"
DEFAULT_FOLDS = 5


@dataclass(frozen=True)
class PolicyAlarm:
    """What ``metadata["policy_alarm"]`` holds (module docstring). ``calibration``: the per-monitor thresholds
    and what they rest on (``PolicyCalibration``); ``monitor``: the one that raises the alarm."""

    monitor: str
    calibration: PolicyCalibration
    policy: str | None = None
    folds: int = DEFAULT_FOLDS
    observation_keys: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not isinstance(self.monitor, str) or self.monitor not in self.calibration.thresholds:
            raise ValueError(f"policy alarm monitor {self.monitor!r} has no calibrated threshold "
                             f"(calibrated: {', '.join(self.calibration.thresholds)})")
        object.__setattr__(self, "observation_keys", tuple(str(k) for k in self.observation_keys))

    @property
    def threshold(self) -> float:
        """The alarm monitor's threshold (+inf: too few rollouts, the alarm can never fire)."""
        return float(self.calibration.thresholds[self.monitor])

    def to_dict(self) -> dict[str, Any]:
        return {"kind": KIND, "monitor": self.monitor, "policy": self.policy, "folds": int(self.folds),
                "observation_keys": list(self.observation_keys), "threshold": json_float(self.threshold),
                **self.calibration.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicyAlarm:
        """Read and check a stored one (anything may be wrong with it): ValueError says what."""
        try:
            cal = PolicyCalibration.from_dict(d)
            return cls(monitor=str(d["monitor"]), calibration=cal, policy=None if d.get("policy") is None
                       else str(d["policy"]), folds=int(d.get("folds", DEFAULT_FOLDS)),
                       observation_keys=tuple(d.get("observation_keys", ())))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed contract metadata.{METADATA_KEY}: {exc!r}") from None


class PolicyMonitorAlarm:
    """The streaming alarm of one session (one thread): fed the monitors' values after each chunk."""

    def __init__(self, spec: PolicyAlarm) -> None:
        self.spec = spec
        self.monitor = spec.monitor
        self.threshold = spec.threshold
        self.reset()

    def reset(self) -> None:
        self.statistic = 0.0
        self.n_alarms = 0

    def update(self, monitors: Mapping[str, float]) -> bool:
        """True on the chunk whose value first exceeds the threshold (strictly) in this episode."""
        value = monitors.get(self.monitor)
        if value is None or not math.isfinite(value):
            return False
        self.statistic = float(value)
        if self.n_alarms == 0 and value > self.threshold:
            self.n_alarms = 1
            return True
        return False

    def state(self) -> dict[str, Any]:
        return {"statistic": json_float(self.statistic), "threshold": json_float(self.threshold),
                "n_alarms": self.n_alarms, "monitor": self.monitor, "policy": self.spec.policy,
                "calibrated_on": self.spec.calibration.calibrated_on}


def fit_families(episodes: Sequence[Sequence[ChunkView]], config: MonitorConfig, observation_keys: Sequence[str],
                 seed: int = 0) -> dict[str, Any]:
    """Every registered family's fitted params on ``episodes`` (JSON round trip: as a contract stores them);
    a family that reads observations is left unfitted (idle) when there are no observation keys."""
    params: dict[str, Any] = {}
    for cls in families():
        if not observation_keys and "observation" in cls.needs:
            continue
        fitted = cls.fit(episodes, config, observation_keys=list(observation_keys), seed=seed)
        if fitted is not None:
            params[cls.name] = json.loads(json.dumps(fitted))
    return params


def cross_fitted_traces(episodes: Sequence[Sequence[ChunkView]], successes: Sequence[bool],
                        lengths: Sequence[int], config: MonitorConfig, dim: int, observation_keys: Sequence[str], *,
                        folds: int = DEFAULT_FOLDS, seed: int = 0) -> list[EpisodeTrace]:
    """Each episode's trace of every metric from params fitted on the other folds (fold = index mod ``folds``)."""
    n = len(episodes)
    if not n == len(successes) == len(lengths):
        raise ValueError("episodes, successes and lengths must have the same length")
    if folds < 2 or n < folds:
        raise ValueError(f"cross-fitting over {folds} folds needs at least {max(folds, 2)} episodes, got {n}")
    fold = np.arange(n) % folds
    out: list[EpisodeTrace | None] = [None] * n
    for f in range(folds):
        params = fit_families([episodes[i] for i in np.flatnonzero(fold != f)], config, observation_keys,
                              seed=seed + f)
        for i in np.flatnonzero(fold == f):
            out[i] = monitor_traces(episodes[i], config, dim, success=bool(successes[i]), length=int(lengths[i]),
                                    params=params)
    return out  # type: ignore[return-value]


def calibrate_policy_alarm(episodes: Sequence[Sequence[ChunkView]], successes: Sequence[bool],
                           lengths: Sequence[int], config: MonitorConfig, dim: int,
                           observation_keys: Sequence[str], *, monitor: str = DEFAULT_MONITOR, beta: float = 0.1,
                           fallback: str = "all", policy: str | None = None, folds: int = DEFAULT_FOLDS,
                           seed: int = 0) -> tuple[PolicyAlarm, dict[str, Any]]:
    """(the PolicyAlarm, the fitted families' params) from a policy's in-distribution rollouts.

    episodes: each rollout's ChunkViews in order (observations at each chunk's request for the fitted families);
    successes / lengths: their outcomes and executed steps. monitor: the metric that raises the alarm.
    Raises ValueError for an unknown monitor, too few rollouts to cross-fit, or a bad beta / fallback.
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    traces = cross_fitted_traces(episodes, successes, lengths, config, dim, observation_keys, folds=folds, seed=seed)
    names = tuple(traces[0].values)
    if monitor not in names:
        raise ValueError(f"unknown monitor {monitor!r}; the registered families report: {', '.join(names)}")
    cal = calibrate_policy(traces, beta, fallback=fallback)
    assert cal.calibrated_on in CALIBRATED_ON
    params = fit_families(episodes, config, observation_keys, seed=seed)
    needs_fit = {m for cls in families() if "observation" in cls.needs for m in cls.metrics}
    if monitor in needs_fit and not any(monitor in cls.metrics for cls in families() if cls.name in params):
        raise ValueError(f"monitor {monitor!r} needs observations: give the rollouts' observation keys")
    return PolicyAlarm(monitor=monitor, calibration=cal, policy=policy, folds=folds,
                       observation_keys=tuple(observation_keys)), params


def with_policy_alarm(contract: Contract, alarm: PolicyAlarm, params: Mapping[str, Any]) -> Contract:
    """A copy of ``contract`` carrying the policy alarm (``metadata["policy_alarm"]``) and the fitted families'
    params (``metadata["monitor_params"]``, replacing any earlier ones); everything else unchanged."""
    d = contract.to_dict()
    meta = dict(d.get("metadata") or {})
    meta["monitor_params"] = json.loads(json.dumps(dict(params)))
    meta[METADATA_KEY] = alarm.to_dict()
    d["metadata"] = meta
    return Contract.from_dict(d)
