"""What the guard did with one chunk: an enforcement report, a monitoring report, and the pair.

All three are immutable (NamedTuples: the guard builds two per chunk on the hot path, and a tuple
costs a fifth of a frozen dataclass). ``SafetyGuard.enforce_chunk`` returns a :class:`ChunkReport`
whose enforcement part is this chunk's and whose monitoring part is the latest one (monitoring
observed through an earlier chunk); ``SafetyGuard.observe`` returns a new :class:`ChunkReport`
with this chunk's monitoring. Nothing is completed in place.

Every ``to_dict()`` holds only JSON/msgpack builtins (no ndarrays, no numpy scalars, no NaN), so it
can ride along an openpi response without breaking ``ActionChunkBroker``. The proxy builds each part's
dict once: the robot's ``safety`` = enforcement dict + the latest monitoring dict; the chunk event =
the same enforcement dict + this chunk's monitoring dict.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from safecontract.proxy.enforcement.violations import Violation, ViolationTable

__all__ = ["WIRE_VIOLATION_LIMIT", "ChunkReport", "EnforcementReport", "MonitoringReport", "json_float"]

#: At most this many violation records go on the wire per chunk (the counts are always complete,
#: and the in-process report keeps every record for the audit log).
WIRE_VIOLATION_LIMIT = 50


class EnforcementReport(NamedTuple):
    """What enforcement did with one chunk (``SafetyGuard.enforce_chunk`` or ``hold``)."""

    chunk: int                      # episode chunk index
    step_start: int                 # episode step index of the chunk's first action
    n_steps: int                    # H, rows of the chunk the robot received
    executed_steps: int             # K <= H, the leading rows the robot executes
    mode: str
    contract: str
    held: bool
    hold_reason: str | None
    modified_steps: int
    max_correction: float           # max |enforced - raw| (env units); NaN when the raw chunk was unusable
    violations: Sequence[Violation]  # a ViolationTable (columns) from the guard; any sequence of records works
    violation_counts: dict[str, int]
    unexecuted_violations: int = 0  # records of steps >= K, counted apart
    guard_us: float = 0.0
    fault: dict[str, Any] | None = None
    #: (H, D) float64 raw chunk the monitors see (None: unusable, a hold, or no policy output)
    raw: np.ndarray | None = None
    #: (S,) float64 robot state given with the chunk (``obs[contract.state_key]``), None when unknown
    state: np.ndarray | None = None
    #: the request's arrival (``time.perf_counter`` seconds), None when the caller did not say
    received_at: float | None = None
    #: the robot's values of the observation keys the monitors read (``SafetyGuard.observation_keys``)
    observation: Mapping[str, np.ndarray] | None = None
    #: (N, H, D) float64 samples of this chunk's observation for the monitors (``ChunkView.samples``), or None
    samples: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        v = self.violations
        shown = v.to_dicts(WIRE_VIOLATION_LIMIT) if isinstance(v, ViolationTable) else [
            r.to_dict() for r in v[:WIRE_VIOLATION_LIMIT]]
        d = {
            "chunk": self.chunk,
            "step_start": self.step_start,
            "n_steps": self.n_steps,
            "executed_steps": self.executed_steps,
            "mode": self.mode,
            "contract": self.contract,
            "held": self.held,
            "hold_reason": self.hold_reason,
            "modified_steps": self.modified_steps,
            "max_correction": json_float(self.max_correction),
            "n_violations": len(v),
            "violation_counts": dict(self.violation_counts),
            "violations": shown,
            "violations_truncated": max(0, len(v) - len(shown)),
            "unexecuted_violations": self.unexecuted_violations,
            "guard_us": json_float(self.guard_us),
        }
        if self.fault:
            d["fault"] = dict(self.fault)
        return d


class MonitoringReport(NamedTuple):
    """Monitors, p-values, soft-tier counts and the alarm after observing one chunk (``SafetyGuard.observe``).

    ``alarm``: an alarm fired while observing that chunk (in a report ``enforce_chunk`` returns: an alarm
    fired on an earlier chunk that no report returned by ``enforce_chunk`` / ``hold`` has carried yet; in a
    report ``step`` returns: either, so an alarm of a chunk whose ``observe`` was skipped is never lost).
    """

    observed_through_chunk: int     # monitors / detector / p-values reflect chunks up to this one (-1: none)
    monitors: dict[str, float]      # every registered monitor family's values (higher = more failure-like)
    p_values: list[float]           # conformal p-value of each executed raw step of that chunk (if a scorer)
    detector: dict[str, Any]        # {"statistic", "threshold", "alarm", "n_alarms", "kind", ...}
    alarm: bool
    soft_exceedances: dict[str, int]  # executed raw steps beyond the SOFT tier, per kind (signals only)
    observe_us: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "monitors": _json_floats(self.monitors),
            "p_values": _json_list(self.p_values),
            "detector": dict(self.detector),
            "alarm": self.alarm,
            "observe_us": json_float(self.observe_us),
            "observed_through_chunk": self.observed_through_chunk,
            "soft_exceedances": dict(self.soft_exceedances),
        }


class ChunkReport(NamedTuple):
    """One chunk's enforcement with the monitoring that goes with it (see the module docstring)."""

    enforcement: EnforcementReport
    monitoring: MonitoringReport

    def to_dict(self) -> dict[str, Any]:
        """The robot's ``safety`` map (without ``session_id``): enforcement + monitoring entries."""
        return {**self.enforcement.to_dict(), **self.monitoring.to_dict()}

    def observed_dict(self) -> dict[str, Any]:
        """The monitoring entries of ``to_dict()`` (``{**enforcement dict, **observed_dict()}`` is ``to_dict()``)."""
        return self.monitoring.to_dict()

    # The fields of both parts, by name (what callers read: ``report.held``, ``report.monitors``, ...).
    chunk = property(lambda self: self.enforcement.chunk)
    step_start = property(lambda self: self.enforcement.step_start)
    n_steps = property(lambda self: self.enforcement.n_steps)
    executed_steps = property(lambda self: self.enforcement.executed_steps)
    mode = property(lambda self: self.enforcement.mode)
    contract = property(lambda self: self.enforcement.contract)
    held = property(lambda self: self.enforcement.held)
    hold_reason = property(lambda self: self.enforcement.hold_reason)
    modified_steps = property(lambda self: self.enforcement.modified_steps)
    max_correction = property(lambda self: self.enforcement.max_correction)
    violations = property(lambda self: self.enforcement.violations)
    violation_counts = property(lambda self: self.enforcement.violation_counts)
    unexecuted_violations = property(lambda self: self.enforcement.unexecuted_violations)
    guard_us = property(lambda self: self.enforcement.guard_us)
    fault = property(lambda self: self.enforcement.fault)
    observed_through_chunk = property(lambda self: self.monitoring.observed_through_chunk)
    monitors = property(lambda self: self.monitoring.monitors)
    p_values = property(lambda self: self.monitoring.p_values)
    detector = property(lambda self: self.monitoring.detector)
    alarm = property(lambda self: self.monitoring.alarm)
    soft_exceedances = property(lambda self: self.monitoring.soft_exceedances)
    observe_us = property(lambda self: self.monitoring.observe_us)


def _json_floats(values: dict[str, float]) -> dict[str, float | None]:
    """{k: json_float(v)}; one pass when every value is already a finite Python float (the common case)."""
    vals = values.values()
    if all(type(v) is float for v in vals) and math.isfinite(sum(vals)):  # (a NaN/inf makes the sum non-finite)
        return dict(values)
    return {k: json_float(v) for k, v in values.items()}


def _json_list(values: Sequence[float | None]) -> list[float | None]:
    """[json_float(v)]; a copy when every value is already a finite Python float (the guard's p-values)."""
    if all(type(v) is float for v in values) and math.isfinite(sum(values)):
        return list(values)
    return [float(p) if p is not None and math.isfinite(p) else None for p in values]


def json_float(x: float | None) -> float | None:
    """A JSON-safe float: None and non-finite values become None (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None  # math, not numpy: ~20x cheaper per scalar (to_dict calls it ~70 times)
