"""An alarm calibrated on a policy's OWN rollouts: per-monitor conformal thresholds over per-episode maxima.

Why: a threshold set from the demonstrations measures distance from the demonstrator, which a learned policy
always is at. Every detector in the literature (STAC, FAIL-Detect, FIPER) calibrates on the policy's own
successful rollouts instead (``shared/design/failure_prediction.md``).

Traces (:class:`EpisodeTrace`): one episode's outcome (``success``), its length in executed steps, and for each
monitor (metric name) its value after every chunk, with the episode step at which that value became known.
:func:`monitor_traces` builds one by streaming an episode's ChunkViews through a ``MonitorSet``, exactly as the
guard does; its last values equal ``offline_metrics`` of the same chunks. A value is *known at* its chunk's
``step_start``: the proxy computes it when the chunk arrives, before the robot executes it.

Threshold (:func:`calibrate_policy`): with M_1..M_n the per-episode maxima of a monitor over n calibration
episodes, ``k = ceil((n+1)(1−β))`` and the threshold is the k-th smallest M. An alarm fires when the trace
exceeds it strictly (``value > threshold``). For a new episode exchangeable with the n,
P(M_new > M_(k)) <= (n+1−k)/(n+1) <= β; ties only lower it. When k > n (n < 1/β − 1) no finite threshold has
that guarantee: the threshold is +inf, the alarm can never fire at that β with that n, and the calibration
says so (``min_episodes``: the smallest n for which it becomes finite).

Which episodes: the policy's in-distribution *successes* (``calibrated_on="successes"``). Fewer successes than
``max(min_episodes, trust_floor)`` (the floor: 20 by default, below which a quantile is too noisy to trust)
give a warning; with ``fallback="all"`` the thresholds then rest on ALL the policy's in-distribution rollouts
(``calibrated_on="all_in_distribution"``), which the calibration says in a warning too: the guarantee is then
about a new in-distribution rollout of any outcome, not a new success (when failures score higher, as a good
monitor's do, it is conservative for successes).

Guard core: numpy only, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from safecontract.proxy.contract.conformal import conformal_quantile_index
from safecontract.proxy.monitors.base import ChunkView, MonitorSet
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.reports import json_float

__all__ = [
    "CALIBRATED_ON",
    "DEFAULT_TRUST_FLOOR",
    "FALLBACKS",
    "EpisodeTrace",
    "PolicyCalibration",
    "calibrate_policy",
    "conformal_threshold",
    "first_alarm",
    "min_episodes_for",
    "monitor_traces",
]

#: What a calibration rests on: the policy's in-distribution successes, or all its in-distribution rollouts.
CALIBRATED_ON: tuple[str, ...] = ("successes", "all_in_distribution")
#: ``fallback`` of :func:`calibrate_policy`: stay on the successes (warn), or use all in-distribution rollouts.
FALLBACKS: tuple[str, ...] = ("none", "all")
#: Fewer calibration successes than this are "too few to trust" even where the quantile is finite.
DEFAULT_TRUST_FLOOR = 20


def _check_beta(beta: float) -> float:
    b = float(beta)
    if not 0.0 < b < 1.0:
        raise ValueError(f"beta must be in (0, 1), got {beta!r}")
    return b


def min_episodes_for(beta: float) -> int:
    """The smallest n for which the conformal quantile ``ceil((n+1)(1−β))`` is <= n (a finite threshold):
    n >= 1/β − 1, checked against :func:`conformal_quantile_index` (β = 0.1 → 9, β = 0.05 → 19)."""
    b = _check_beta(beta)
    n = max(1, math.ceil(1.0 / b - 1.0) - 2)  # just below the closed form; n − k(n) is non-decreasing in n
    while conformal_quantile_index(n, b) > n:
        n += 1
    return n


def conformal_threshold(maxima: Sequence[float] | np.ndarray, beta: float) -> tuple[float, int]:
    """(threshold, k): the k-th smallest of the n maxima, k = ceil((n+1)(1−β)); +inf when k > n (no finite
    threshold bounds the false-alarm rate by β with n episodes)."""
    b = _check_beta(beta)
    m = np.sort(np.asarray(maxima, dtype=np.float64).ravel())
    if m.size == 0:
        raise ValueError("no calibration maxima")
    if np.isnan(m).any():
        raise ValueError("calibration maxima contain NaN")
    k = conformal_quantile_index(int(m.size), b)
    return (float(m[k - 1]) if k <= m.size else math.inf), k


def first_alarm(steps: np.ndarray, values: np.ndarray, threshold: float) -> int | None:
    """The first step at which ``values`` exceeds ``threshold`` (strictly), None if never."""
    hit = np.flatnonzero(np.asarray(values) > threshold)
    return int(steps[hit[0]]) if hit.size else None


@dataclass(frozen=True, eq=False)
class EpisodeTrace:
    """One episode's monitor traces.

    success: the episode's outcome. length: executed steps (the episode's end, for leads).
    steps: (C,) int64, non-decreasing, in [0, length]: the step at which each value became known.
    values: metric name -> (C,) float64 (finite), the monitor's value after each chunk.
    Arrays are stored read-only; ``values`` is a read-only mapping.
    """

    success: bool
    length: int
    steps: np.ndarray
    values: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.length, bool) or int(self.length) != self.length or self.length < 0:
            raise ValueError(f"length must be an integer >= 0, got {self.length!r}")
        steps = np.asarray(self.steps)
        if steps.ndim != 1:
            raise ValueError(f"steps must be 1-D, got shape {steps.shape}")
        if steps.dtype.kind not in "iu" and steps.size and not (steps == np.floor(steps)).all():
            raise ValueError(f"steps must be integers, got {steps.tolist()}")
        steps = steps.astype(np.int64)
        if steps.size and (steps[0] < 0 or steps[-1] > self.length or (steps[1:] < steps[:-1]).any()):
            raise ValueError(f"steps must be non-decreasing in [0, length={self.length}], got {steps.tolist()}")
        steps.flags.writeable = False
        vals: dict[str, np.ndarray] = {}
        for name, v in dict(self.values).items():
            a = np.array(v, dtype=np.float64).ravel()
            if a.shape != steps.shape:
                raise ValueError(f"trace {name!r} has {a.size} values for {steps.size} steps")
            if not np.isfinite(a).all():
                raise ValueError(f"trace {name!r} contains NaN or Inf (a monitor's values are finite floats)")
            a.flags.writeable = False
            vals[str(name)] = a
        object.__setattr__(self, "success", bool(self.success))
        object.__setattr__(self, "length", int(self.length))
        object.__setattr__(self, "steps", steps)
        object.__setattr__(self, "values", MappingProxyType(vals))

    @property
    def monitors(self) -> tuple[str, ...]:
        return tuple(self.values)

    def maximum(self, name: str) -> float:
        """The monitor's maximum over the episode (raises for an episode with no values)."""
        v = self.values[name]
        if v.size == 0:
            raise ValueError(f"trace {name!r} is empty: an episode with no chunks has no maximum")
        return float(v.max())

    def running_max(self, name: str, step: int) -> float | None:
        """The monitor's maximum over the values known at or before ``step``; None if none was known yet."""
        n = int(np.searchsorted(self.steps, step, side="right"))
        return float(self.values[name][:n].max()) if n else None

    def alarm(self, name: str, threshold: float) -> int | None:
        """First step at which the monitor exceeds ``threshold`` (None if never)."""
        return first_alarm(self.steps, self.values[name], threshold)

    def to_dict(self) -> dict[str, Any]:
        return {"success": self.success, "length": self.length, "steps": self.steps.tolist(),
                "values": {k: v.tolist() for k, v in self.values.items()}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeTrace:
        return cls(bool(d["success"]), int(d["length"]), np.asarray(d.get("steps", ()), dtype=np.int64),
                   {k: np.asarray(v, dtype=np.float64) for k, v in dict(d.get("values", {})).items()})


def monitor_traces(chunks: Sequence[ChunkView], config: MonitorConfig | None = None, dim: int | None = None,
                   families: Sequence[str] | None = None, *, success: bool, length: int | None = None,
                   backend: str = "numpy", params: Mapping[str, Mapping[str, Any]] | None = None) -> EpisodeTrace:
    """Stream one episode's ChunkViews through a fresh ``MonitorSet`` and record every metric after each chunk.

    chunks: the episode's views in order (``previous_raw`` / ``previous_executed`` filled in from the order
    where a view has none, as ``offline_metrics`` does). success: its outcome. length: its executed steps
    (default: the last chunk's ``step_start`` + its executed steps). A value is known at its chunk's
    ``step_start``; a record that never filled ``step_start`` in (every view 0) is counted from the executed
    steps instead. params: the fitted families' parameters by name (``contract.metadata["monitor_params"]``).
    The last values equal ``offline_metrics(chunks, config, dim=dim, families=families, params=params)``.
    """
    if dim is None:
        if not chunks:
            raise ValueError("monitor_traces of an empty episode needs dim")
        dim = int(chunks[0].raw.shape[1])
    monitors = MonitorSet(config or MonitorConfig(), dim, backend=backend, families=families, params=params)
    names = tuple(monitors.values())
    rows: list[list[float]] = []
    starts: list[int] = []
    ks: list[int] = []
    prev: ChunkView | None = None
    for view in chunks:
        if prev is not None and view.previous_raw is None:
            view = view._replace(previous_raw=prev.raw, previous_executed=prev.executed.shape[0])
        vals = monitors.update(view)
        rows.append([float(vals[n]) for n in names])
        starts.append(int(view.step_start))
        ks.append(int(view.executed.shape[0]))
        prev = view
    if len(starts) > 1 and not any(starts):
        starts = np.concatenate(([0], np.cumsum(ks)[:-1])).tolist()
    if length is None:
        length = starts[-1] + ks[-1] if starts else 0
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(names))
    return EpisodeTrace(success, int(length), np.asarray(starts, dtype=np.int64),
                        {n: table[:, i] for i, n in enumerate(names)})


@dataclass(frozen=True, eq=False)
class PolicyCalibration:
    """Per-monitor alarm thresholds calibrated on a policy's own rollouts (module docstring).

    beta: the target P(a new successful in-distribution episode alarms). calibrated_on: one of
    ``CALIBRATED_ON``. n_episodes: the episodes the thresholds rest on; n_successes / n_rollouts: the
    successes and all in-distribution rollouts offered. rank: k = ceil((n+1)(1−β)) (> n_episodes: every
    threshold is +inf). min_episodes: the n at which the quantile becomes finite; trust_floor: the n below
    which it is "too few to trust". thresholds: monitor -> threshold (+inf = unattainable).
    warnings: human-readable caveats (too few successes, fallback, infinite thresholds).
    """

    beta: float
    calibrated_on: str
    n_episodes: int
    n_successes: int
    n_rollouts: int
    rank: int
    min_episodes: int
    trust_floor: int
    thresholds: Mapping[str, float]
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.calibrated_on not in CALIBRATED_ON:
            raise ValueError(f"calibrated_on must be one of {CALIBRATED_ON}, got {self.calibrated_on!r}")
        _check_beta(self.beta)
        object.__setattr__(self, "thresholds",
                           MappingProxyType({str(k): float(v) for k, v in dict(self.thresholds).items()}))
        object.__setattr__(self, "warnings", tuple(str(w) for w in self.warnings))

    @property
    def finite(self) -> bool:
        """Whether the quantile is finite (k <= n): otherwise no alarm can fire."""
        return self.rank <= self.n_episodes

    @property
    def guarantee(self) -> float:
        """The bound (n+1−k)/(n+1) on P(a new exchangeable episode alarms); 0 when the alarm cannot fire."""
        return 1.0 - self.rank / (self.n_episodes + 1.0) if self.finite else 0.0

    @property
    def monitors(self) -> tuple[str, ...]:
        return tuple(self.thresholds)

    def alarm(self, trace: EpisodeTrace, monitor: str) -> int | None:
        """First step at which ``trace``'s ``monitor`` exceeds its calibrated threshold (None if never)."""
        return trace.alarm(monitor, self.thresholds[monitor])

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe: an unattainable (+inf) threshold is written as None."""
        return {"beta": self.beta, "calibrated_on": self.calibrated_on, "n_episodes": self.n_episodes,
                "n_successes": self.n_successes, "n_rollouts": self.n_rollouts, "rank": self.rank,
                "min_episodes": self.min_episodes, "trust_floor": self.trust_floor,
                "guarantee": self.guarantee, "finite": self.finite,
                "thresholds": {k: json_float(v) for k, v in self.thresholds.items()},
                "warnings": list(self.warnings)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicyCalibration:
        return cls(beta=float(d["beta"]), calibrated_on=str(d["calibrated_on"]), n_episodes=int(d["n_episodes"]),
                   n_successes=int(d["n_successes"]), n_rollouts=int(d["n_rollouts"]), rank=int(d["rank"]),
                   min_episodes=int(d["min_episodes"]), trust_floor=int(d["trust_floor"]),
                   thresholds={k: (math.inf if v is None else float(v)) for k, v in dict(d["thresholds"]).items()},
                   warnings=tuple(d.get("warnings", ())))


def _common_monitors(traces: Sequence[EpisodeTrace], monitors: Iterable[str] | None) -> tuple[str, ...]:
    if monitors is not None:
        names = tuple(monitors)
    else:
        names = traces[0].monitors
    for t in traces:
        missing = [n for n in names if n not in t.values]
        if missing:
            raise ValueError(f"a trace lacks monitors {missing}")
    return names


def calibrate_policy(traces: Sequence[EpisodeTrace], beta: float = 0.1, *, fallback: str = "none",
                     trust_floor: int = DEFAULT_TRUST_FLOOR,
                     monitors: Iterable[str] | None = None) -> PolicyCalibration:
    """Thresholds from a policy's in-distribution rollouts (module docstring).

    traces: the policy's in-distribution rollouts of any outcome. fallback ``"none"``: always rest on the
    successes (warn when too few); ``"all"``: when the successes are fewer than ``max(min_episodes(β),
    trust_floor)``, rest on all the rollouts and say so. monitors: which metrics (default: the first trace's).
    """
    b = _check_beta(beta)
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    if isinstance(trust_floor, bool) or int(trust_floor) != trust_floor or trust_floor < 1:
        raise ValueError(f"trust_floor must be an integer >= 1, got {trust_floor!r}")
    traces = list(traces)
    if not traces:
        raise ValueError("calibrate_policy needs at least one rollout")
    names = _common_monitors(traces, monitors)
    successes = [t for t in traces if t.success]
    n_s, n_all = len(successes), len(traces)
    need_n = min_episodes_for(b)
    need = max(need_n, int(trust_floor))
    warnings: list[str] = []
    basis, on = successes, "successes"
    if n_s < need:
        if fallback == "all" and n_all > n_s:
            basis, on = traces, "all_in_distribution"
            warnings.append(
                f"only {n_s} successful rollouts (fewer than {need}: {need_n} for a finite quantile at "
                f"beta={b:g}, {int(trust_floor)} to trust it): thresholds rest on all {n_all} in-distribution "
                f"rollouts, failures included; the bound beta is then on a new in-distribution rollout of any "
                f"outcome, not on a new success")
        elif n_s >= need_n:
            warnings.append(f"only {n_s} successful rollouts: too few to trust (floor {int(trust_floor)}); "
                            f"the threshold is finite but noisy")
    n = len(basis)
    thresholds: dict[str, float] = {}
    k = conformal_quantile_index(max(n, 1), b)
    if n == 0:
        thresholds = dict.fromkeys(names, math.inf)
        warnings.append(f"no successful rollouts to calibrate on: the alarm can never fire (beta={b:g} needs "
                        f"at least {need_n}, {int(trust_floor)} to trust)")
        k = 1
    else:
        for name in names:
            thresholds[name], k = conformal_threshold([t.maximum(name) for t in basis], b)
        if k > n:
            warnings.append(f"with {n} {'successes' if on == 'successes' else 'rollouts'} the conformal quantile "
                            f"(rank {k} of {n}) is infinite: the alarm can never fire at beta={b:g}; it needs "
                            f"at least {need_n} episodes ({int(trust_floor)} to trust)")
    return PolicyCalibration(beta=b, calibrated_on=on, n_episodes=n, n_successes=n_s, n_rollouts=n_all, rank=k,
                             min_episodes=need_n, trust_floor=int(trust_floor), thresholds=thresholds,
                             warnings=tuple(warnings))
