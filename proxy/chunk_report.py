"""ChunkReport: what the guard did with one chunk; its ``to_dict()`` is what the proxy sends under "safety".

Every field is JSON/msgpack-safe after ``to_dict()`` (no ndarrays, no numpy scalars, no NaN), so it
can ride along an openpi response without breaking ``ActionChunkBroker``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from safecontract.proxy.violations import Violation, ViolationTable

__all__ = ["WIRE_VIOLATION_LIMIT", "ChunkReport", "json_float"]

#: At most this many violation records go on the wire per chunk (the counts are always complete,
#: and the in-process report keeps every record for the audit log).
WIRE_VIOLATION_LIMIT = 50


@dataclass(slots=True)
class ChunkReport:
    """What the guard did with one chunk. `to_dict()` is what the proxy sends under "safety"."""

    chunk: int
    step_start: int
    n_steps: int
    executed_steps: int
    mode: str
    contract: str
    held: bool
    hold_reason: str | None
    modified_steps: int
    max_correction: float
    violations: Sequence[Violation]  # a ViolationTable (columns) from the guard; any sequence of records works
    violation_counts: dict[str, int]
    monitors: dict[str, float]
    p_values: list[float]
    detector: dict[str, Any]
    alarm: bool
    guard_us: float = 0.0
    fault: dict[str, Any] | None = None
    unexecuted_violations: int = 0
    observed_through_chunk: int = -1  # monitors/detector/p-values reflect chunks up to this one
    observe_us: float = 0.0
    # Executed raw steps beyond the SOFT tier, per kind (bounds, velocity, acceleration): signals
    # only, the soft tier never changes an action. Filled by the monitoring half (observe).
    soft_exceedances: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        v = self.violations
        shown = v.to_dicts(WIRE_VIOLATION_LIMIT) if isinstance(v, ViolationTable) else [
            r.to_dict() for r in v[:WIRE_VIOLATION_LIMIT]]
        return {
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
            "n_violations": len(self.violations),
            "violation_counts": dict(self.violation_counts),
            "violations": shown,
            "violations_truncated": max(0, len(self.violations) - len(shown)),
            "unexecuted_violations": self.unexecuted_violations,
            "monitors": _json_floats(self.monitors),
            "p_values": _json_list(self.p_values),
            "detector": dict(self.detector),
            "alarm": self.alarm,
            "guard_us": json_float(self.guard_us),
            "observe_us": json_float(self.observe_us),
            "observed_through_chunk": self.observed_through_chunk,
            "soft_exceedances": dict(self.soft_exceedances),
            **({"fault": dict(self.fault)} if self.fault else {}),
        }


    def observed_dict(self) -> dict[str, Any]:
        """The `to_dict()` entries that `SafetyGuard.observe` fills in (monitors, p-values, detector,
        alarm, soft-tier counts, observe time): ``{**d, **report.observed_dict()}`` equals
        ``report.to_dict()`` when ``d`` is this report's ``to_dict()`` from before it was observed, without
        converting its violation records again."""
        return {
            "monitors": _json_floats(self.monitors),
            "p_values": _json_list(self.p_values),
            "detector": dict(self.detector),
            "alarm": self.alarm,
            "observe_us": json_float(self.observe_us),
            "observed_through_chunk": self.observed_through_chunk,
            "soft_exceedances": dict(self.soft_exceedances),
        }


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
