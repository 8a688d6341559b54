"""Trust numbers of a (policy, condition) run, and the exact replay of its alarms.

``trust_summary`` is what the experiment shows of trust, computed from the episode RECORDS
(``episodes.jsonl``, what the runner and the proxy said), per (policy, condition):

* steps modified: executed steps whose action differs from the policy's raw action (enforcement or
  a hold), as a count and a fraction of all executed steps (``safety.executed_modified_steps``);
* false alarms: successful episodes with at least one alarm (``safety.alarms`` > 0, the proxy's own
  count, which the outcome POST returns) / successful episodes, Wilson 95 % CI;
* detection: failed episodes with an alarm / failed episodes, Wilson 95 % CI;
* lead time (steps) of each alarmed failure: its length minus ``safety.first_alarm_step``, the step
  at which the robot first received an alarm flag (one chunk after the detector fired: the proxy
  answers before it observes). An alarm the robot never received (raised on the episode's last
  chunk) has lead time 0: it gave no warning before the end.

``replay_alarms`` re-runs the recorded raw chunks through a ``SafetyGuard`` built from the stored
contract in monitor mode (the package docstring says why it is exact) and gives the detector's own
knowledge time; its alarm counts are checked against the records.
"""

from __future__ import annotations

from itertools import pairwise
from typing import Any

import numpy as np

Episodes = list[tuple[dict[str, Any], dict[str, np.ndarray]]]


def _r(x: float | None, nd: int = 6) -> float | None:
    """Round for the results file; None and non-finite become None."""
    if x is None or not np.isfinite(float(x)):
        return None
    return round(float(x), nd)


def rate(k: int, n: int) -> dict[str, Any]:
    """{"k", "n", "rate", "wilson_ci95"} of k events in n trials (rate/CI None when n = 0)."""
    from safecontract.proxy.selection.stats import wilson_ci

    if n == 0:
        return {"k": 0, "n": 0, "rate": None, "wilson_ci95": None}
    lo, hi = wilson_ci(k, n)
    return {"k": k, "n": n, "rate": _r(k / n), "wilson_ci95": [_r(lo), _r(hi)]}


def _quartiles(values: list[int]) -> dict[str, Any]:
    q = np.percentile(values, [0, 25, 50, 75, 100]).tolist() if values else [None] * 5
    return {"values": sorted(values), "min": _r(q[0]), "q25": _r(q[1]), "median": _r(q[2]), "q75": _r(q[3]),
            "max": _r(q[4])}


def executed_modified(rec: dict[str, Any], arrs: dict[str, np.ndarray]) -> int:
    """Executed steps changed by the proxy: the record's count, else counted from the episode's arrays."""
    s = rec.get("safety") or {}
    if s.get("executed_modified_steps") is not None:
        return int(s["executed_modified_steps"])
    ex = np.asarray(arrs["executed_actions"], dtype=np.float64)
    raw = np.asarray(arrs["raw_actions"], dtype=np.float64)
    return int(np.count_nonzero(np.any(ex != raw, axis=-1))) if ex.size else 0


def trust_summary(eps: Episodes) -> dict[str, Any]:
    """Steps modified, false alarms on successes, detection on failures, lead times (module docstring).

    Episodes whose record has no alarm count (no proxy in the loop) are left out of the alarm rates.
    """
    executed = modified = 0
    succ_n = succ_alarmed = fail_n = fail_alarmed = 0
    lead: list[int] = []
    for rec, arrs in eps:
        executed += int(rec.get("steps", 0) or 0)
        modified += executed_modified(rec, arrs)
        s = rec.get("safety") or {}
        if s.get("alarms") is None:
            continue
        alarmed = int(s["alarms"]) > 0
        if rec.get("success"):
            succ_n += 1
            succ_alarmed += int(alarmed)
        else:
            fail_n += 1
            if alarmed:
                fail_alarmed += 1
                first = s.get("first_alarm_step")
                steps = int(rec.get("steps", 0) or 0)
                lead.append(0 if first is None else max(0, steps - int(first)))
    return {"executed_steps": executed, "steps_modified": modified,
            "steps_modified_fraction": _r(modified / executed) if executed else None,
            "false_alarms_on_successes": rate(succ_alarmed, succ_n),
            "detection_on_failures": rate(fail_alarmed, fail_n),
            "lead_time_steps": _quartiles(lead)}


def _step_or_skip(guard: Any, chunk: np.ndarray) -> Any:
    """guard.step(chunk)'s report, or None when no safe action is known for an unusable first chunk
    (the proxy held it: a held chunk updates no monitor and no detector)."""
    from safecontract.proxy.guard import NoSafeActionError

    try:
        return guard.step(chunk)[1]
    except NoSafeActionError:
        return None


def replay_alarms(eps: Episodes, contract: dict[str, Any], exec_steps: int | None) -> dict[str, Any]:
    """Alarm lead times of the contract's detector by exact replay of the raw executed chunks."""
    from safecontract.proxy.contract.model import Contract
    from safecontract.proxy.guard import SafetyGuard

    c = Contract.from_dict(contract)
    guards: dict[int | None, SafetyGuard] = {}
    lead: list[int] = []
    fail_n = fail_alarmed = succ_n = succ_alarmed = mismatches = tail_alarms = 0
    detector: str | None = None
    for rec, arrs in eps:
        raw = np.asarray(arrs["raw_actions"], dtype=np.float64)
        starts = np.flatnonzero(np.asarray(arrs.get("chunk_start", np.zeros(0, bool)), dtype=bool))
        k = rec.get("exec_steps") or exec_steps
        if raw.shape[0] == 0:
            continue
        if starts.size == 0 or starts[0] != 0:
            starts = np.arange(0, raw.shape[0], int(k or raw.shape[0]))
        guard = guards.get(k)
        if guard is None:
            guard = guards[k] = SafetyGuard(c, "monitor", executed_steps=k)
        guard.reset()
        first: int | None = None
        n_alarms = 0
        last_alarm = False
        bounds = list(starts) + [raw.shape[0]]
        for a, b in pairwise(bounds):
            report = _step_or_skip(guard, raw[a:b])
            last_alarm = bool(report is not None and report.alarm)
            if report is not None and detector is None:
                detector = (report.detector or {}).get("kind")
            if last_alarm:
                n_alarms += 1
                if first is None:
                    first = int(a)
        recorded = (rec.get("safety") or {}).get("alarms")
        if recorded is not None and int(recorded) != n_alarms:
            # Only the last chunk may legitimately disagree: (a) the proxy scores all K steps of it
            # while the robot may have stopped inside it (one more proxy alarm, on steps never
            # executed); (b) a proxy that observes a chunk after answering it tells the robot about an
            # alarm in the NEXT response, so an alarm on the last chunk never reaches the robot's tally.
            truncated = k is not None and bounds[-1] - bounds[-2] < int(k)
            diff = int(recorded) - n_alarms
            if (diff == 1 and truncated) or (diff == -1 and last_alarm):
                tail_alarms += 1
            else:
                mismatches += 1
        if rec.get("success"):
            succ_n += 1
            succ_alarmed += int(first is not None)
        else:
            fail_n += 1
            if first is not None:
                fail_alarmed += 1
                lead.append(int(raw.shape[0]) - first)
    return {"detector": detector, "method": "replay", "detection_on_failures": rate(fail_alarmed, fail_n),
            "false_alarms_on_successes": rate(succ_alarmed, succ_n), "lead_time_steps": _quartiles(lead),
            "replay_alarm_mismatches": mismatches, "alarm_count_differs_on_last_chunk": tail_alarms}


__all__ = ["executed_modified", "rate", "replay_alarms", "trust_summary"]
