"""SafetyGuard: one robot session's contract, enforcement, monitors and change detector.

The guard is what the proxy runs on every action chunk, and what anyone can run in-process:

    guard = SafetyGuard.from_demos(demo_episodes, mode="clip")
    enforced, report = guard.step(chunk)        # chunk: (H, D) float, env units

Invariants (for every mode, every input):
- `enforced` is a finite (H', D) float array (H' = H when the chunk had a valid shape, otherwise the
  horizon of the last good chunk, or 1): NaN, Inf, a wrong shape or a non-numeric dtype never pass.
- Monitors and the detector see the **raw** executed steps of each chunk (what the policy asked
  for, as in the paper's monitor runs), not the enforced ones; an invalid chunk updates nothing.
- The report's `to_dict()` holds only JSON/msgpack builtins (no ndarrays), so it can be added to
  an openpi response without breaking `ActionChunkBroker`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safecontract.proxy.calibrate import CalibrationReport, ConformalScorer, calibrate
from safecontract.proxy.contract import Contract
from safecontract.proxy.detect import BernoulliCUSUM, PaperCUSUM
from safecontract.proxy.enforce import MODES, Enforcer, Violation
from safecontract.proxy.monitors import MonitorConfig, StreamingMonitors

#: At most this many violation records go on the wire per chunk (the counts are always complete,
#: and the in-process report keeps every record for the audit log).
WIRE_VIOLATION_LIMIT = 50


class NoSafeActionError(ValueError):
    """A hold is needed but no safe action is known (monitor-only guard before any valid chunk).

    Commanding an invented pose would be worse than stopping: the service answers the robot with an
    error instead.
    """


@dataclass
class DetectorConfig:
    """Change detector on conformal p-value exceedances `x_t = 1[p_t < alpha]`.

    The LLR CUSUM tests exceedance rate p0 = alpha (in control) against p1 (shifted); its threshold
    is chosen so the computed in-control average run length is `target_arl0` steps.
    """

    alpha: float = 0.05
    p1: float = 0.25
    target_arl0: float = 10_000.0
    paper_k: float | None = None  # paper CUSUM drift; defaults to alpha (algorithms.md §3.1)
    paper_h: float = 3.0  # the paper's SafetyGuard default


@dataclass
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
    violations: list[Violation]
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

    def to_dict(self) -> dict[str, Any]:
        shown = self.violations[:WIRE_VIOLATION_LIMIT]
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
            "max_correction": _f(self.max_correction),
            "n_violations": len(self.violations),
            "violation_counts": dict(self.violation_counts),
            "violations": [v.to_dict() for v in shown],
            "violations_truncated": max(0, len(self.violations) - len(shown)),
            "unexecuted_violations": self.unexecuted_violations,
            "monitors": {k: _f(v) for k, v in self.monitors.items()},
            "p_values": [_f(p) for p in self.p_values],
            "detector": dict(self.detector),
            "alarm": self.alarm,
            "guard_us": _f(self.guard_us),
            "observe_us": _f(self.observe_us),
            "observed_through_chunk": self.observed_through_chunk,
            **({"fault": dict(self.fault)} if self.fault else {}),
        }


def _f(x: float) -> float | None:
    """A JSON-safe float: non-finite values become None (JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


class SafetyGuard:
    """Contract + enforcement + streaming monitors + change detection for one robot session.

    contract: the contract to enforce, or None for monitor-only mode (nothing is enforced except
        that non-finite / wrongly shaped / non-numeric chunks are still replaced by a hold).
    mode: one of "monitor", "clip", "scale", "reject".
    executed_steps: K, how many leading steps of each chunk the robot executes (openpi's
        ActionChunkBroker action_horizon). None = the whole chunk. Monitors, p-values and the
        carried "last executed action" use only these K steps.
    monitor_config: thresholds for the streaming monitors (default: from the contract).
    scorer: conformal scorer for p-values (default: from `contract.metadata["conformal"]` if any).
    """

    def __init__(
        self,
        contract: Contract | None,
        mode: str = "clip",
        *,
        executed_steps: int | None = None,
        monitor_config: MonitorConfig | None = None,
        scorer: ConformalScorer | None = None,
        detector: DetectorConfig | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}; got {mode!r}")
        if executed_steps is not None and executed_steps < 1:
            raise ValueError(f"executed_steps must be >= 1 or None; got {executed_steps}")
        if contract is None and mode != "monitor":
            raise ValueError("a guard without a contract can only run in 'monitor' mode")
        self.contract = contract
        self.mode = mode
        self.executed_steps = executed_steps
        self.detector_config = detector or DetectorConfig()
        if scorer is None and contract is not None and "conformal" in contract.metadata:
            scorer = ConformalScorer.from_dict(contract.metadata["conformal"])
        if monitor_config is None and contract is not None and "monitors" in contract.metadata:
            monitor_config = MonitorConfig.from_dict(contract.metadata["monitors"])
        self.scorer = scorer
        self._monitor_config = monitor_config
        self._dim: int | None = contract.dim if contract is not None else None
        self._enforcer: Enforcer | None = None
        self._monitors: StreamingMonitors | None = None
        self._detector = _llr_cusum(
            self.detector_config.alpha, self.detector_config.p1, self.detector_config.target_arl0
        )
        k = self.detector_config.paper_k
        self._paper_cusum = PaperCUSUM(k=self.detector_config.alpha if k is None else k, h=self.detector_config.paper_h)
        self._last_horizon = 1
        self._last_monitors: dict[str, float] = {}
        #: the calibration report when the guard was built by `from_demos`, else None
        self.calibration_report: CalibrationReport | None = None
        self.reset()

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_contract(cls, contract: Contract, mode: str = "clip", **kwargs: Any) -> SafetyGuard:
        return cls(contract, mode, **kwargs)

    @classmethod
    def from_demos(
        cls,
        episodes: Sequence[np.ndarray],
        *,
        alpha: float = 0.05,
        mode: str = "clip",
        seed: int = 0,
        envelope: tuple[np.ndarray, np.ndarray] | None = None,
        executed_steps: int | None = None,
        name: str = "contract",
        **calibrate_kwargs: Any,
    ) -> SafetyGuard:
        """Calibrate a contract from demonstration episodes ((T_i, D) arrays) and build a guard.

        The calibration report is available as `guard.calibration_report`.
        """
        contract, report = calibrate_contract(
            episodes, alpha=alpha, seed=seed, envelope=envelope, name=name, **calibrate_kwargs
        )
        guard = cls(contract, mode, executed_steps=executed_steps, detector=DetectorConfig(alpha=alpha))
        guard.calibration_report = report
        return guard

    # ------------------------------------------------------------------ the hot path
    def step(self, chunk: Any) -> tuple[np.ndarray, ChunkReport]:
        """Validate, enforce and monitor one chunk. chunk: (H, D) numeric, env units.

        Same as `enforce_chunk` followed by `observe`: the report is complete (this chunk's
        monitors, p-values and alarm).
        """
        enforced, report = self.enforce_chunk(chunk)
        self.observe(report)
        self._alarms_unreported = 0  # delivered in this very report
        return enforced, report

    def enforce_chunk(self, chunk: Any) -> tuple[np.ndarray, ChunkReport]:
        """The latency-critical half of `step`: validate and enforce; monitors are not updated yet.

        The report's monitors and detector show the state observed through the previous chunk
        (`observed_through_chunk`), its p-values are empty, and `alarm` is True when an alarm raised
        while observing an earlier chunk has not been reported yet. Call `observe(report)` before
        the next chunk (the proxy does it after the response went out, so monitoring never delays
        the robot).
        """
        t0 = time.perf_counter()
        if self._pending is not None:
            self._observe_pending()  # the caller skipped observe(): never lose a chunk's monitoring
        self._chunk_index += 1
        arr = _as_array(chunk)
        if self._dim is None and arr is not None and arr.ndim == 2 and arr.shape[1] >= 1:
            self._init_dim(arr.shape[1])
        enforcer = self._ensure_enforcer()
        if enforcer is None:
            # Monitor-only guard that has never seen a usable chunk: nothing to hold at.
            raise NoSafeActionError(
                "first chunk is not a 2-D numeric (H, D) array and the guard has no contract to hold at"
            )
        had_last = enforcer.last_action is not None
        result = enforcer.enforce(chunk, chunk_index=self._chunk_index, step_start=self._step)
        if result.held and not had_last and self.contract is None and not _has_finite_row(arr, self._dim):
            # A monitor-only guard would have to invent a pose (the "midpoint" of no bounds is 0).
            raise NoSafeActionError(
                f"first chunk is unusable ({result.hold_reason}) and a monitor-only guard knows no safe action"
            )
        enforced = result.actions
        horizon = enforced.shape[0]
        k = horizon if self.executed_steps is None else min(self.executed_steps, horizon)

        # Monitors see what the policy asked for whenever that is a usable array (also when the
        # chunk was rejected); an invalid chunk (NaN, shape, dtype) updates nothing.
        raw_ok = _is_valid_raw(arr, self._dim) and arr.shape == enforced.shape
        self._last_horizon = horizon
        self._step += k

        # Violations of steps the robot will not execute (index >= K) are not violations of the
        # robot's motion; they are counted apart. Whole-chunk records (shape, dtype) have index 0.
        executed = [v for v in result.violations if v.index < k]
        unexecuted = len(result.violations) - len(executed)
        counts = Counter(v.kind for v in executed)
        if raw_ok:
            correction = np.abs(enforced - np.asarray(arr, dtype=np.float64))
            max_correction = float(correction.max()) if correction.size else 0.0
        else:
            max_correction = float("nan")
        report = ChunkReport(
            chunk=self._chunk_index,
            step_start=self._step - k,
            n_steps=horizon,
            executed_steps=k,
            mode=self.mode,
            contract=self.contract.name if self.contract is not None else "none",
            held=result.held,
            hold_reason=result.hold_reason,
            modified_steps=int(np.count_nonzero(result.modified)),
            max_correction=max_correction,
            violations=executed,
            violation_counts=dict(counts),
            unexecuted_violations=unexecuted,
            monitors=dict(self._last_monitors),
            p_values=[],
            detector=self._detector_state(),
            alarm=self._alarms_unreported > 0,
            observed_through_chunk=self._observed_chunk,
        )
        self._alarms_unreported = 0
        self._pending = (report, np.asarray(arr[:k], dtype=np.float64) if raw_ok else None)
        self._totals.update(counts)
        self._n_chunks += 1
        self._n_holds += int(result.held)
        report.guard_us = (time.perf_counter() - t0) * 1e6
        return enforced, report

    def observe(self, report: ChunkReport) -> ChunkReport:
        """The monitoring half of `step`: streaming monitors, p-values and change detection for the
        raw executed steps of the chunk `enforce_chunk` returned `report` for. Completes `report`
        in place (its `alarm` then means: an alarm fired on this chunk) and returns it.
        Idempotent; a report of an older chunk, or after `reset()`, is returned unchanged.
        """
        if self._pending is not None and self._pending[0] is report:
            self._observe_pending()
        return report

    def _observe_pending(self) -> None:
        t0 = time.perf_counter()
        report, raw_exec = self._pending  # type: ignore[misc]
        self._pending = None
        alarm = False
        p_values: list[float] = []
        if raw_exec is not None:
            self._last_monitors = self._monitors.update(raw_exec) if self._monitors else {}
            if self.scorer is not None:
                p = self.scorer.p_values(raw_exec)
                p_values = p.tolist()
                exceed = p < self.detector_config.alpha
                alarm = bool(self._detector.update(exceed))
                self._paper_cusum.update(exceed)
        self._observed_chunk = report.chunk
        report.monitors = dict(self._last_monitors)
        report.p_values = p_values
        report.detector = self._detector_state()
        report.alarm = alarm
        report.observed_through_chunk = report.chunk
        report.observe_us = (time.perf_counter() - t0) * 1e6
        self._n_alarms += int(alarm)
        self._alarms_unreported += int(alarm)

    def hold(self, horizon: int | None = None, reason: str = "fault", fault: dict[str, Any] | None = None) -> tuple[np.ndarray, ChunkReport]:
        """A hold chunk at the last safe action (watchdog path: upstream slow, dead or invalid).

        horizon: rows of the hold chunk (default: the last chunk's horizon). Monitors are not
        updated: no policy output was seen.
        """
        if self._pending is not None:
            self._observe_pending()
        enforcer = self._ensure_enforcer()
        if enforcer is None or (self.contract is None and enforcer.last_action is None):
            raise NoSafeActionError("cannot hold: a monitor-only guard that has executed no action knows no safe pose")
        h = int(horizon or self._last_horizon)
        self._chunk_index += 1
        chunk = enforcer.hold_chunk(h, enforcer.contract.dim, np.float64)
        k = h if self.executed_steps is None else min(self.executed_steps, h)
        self._step += k
        self._n_chunks += 1
        self._n_holds += 1
        report = ChunkReport(
            chunk=self._chunk_index,
            step_start=self._step - k,
            n_steps=h,
            executed_steps=k,
            mode=self.mode,
            contract=self.contract.name if self.contract is not None else "none",
            held=True,
            hold_reason=reason,
            modified_steps=h,
            max_correction=float("nan"),
            violations=[],
            violation_counts={},
            monitors=dict(self._last_monitors),
            p_values=[],
            detector=self._detector_state(),
            alarm=self._alarms_unreported > 0,
            fault=fault,
            observed_through_chunk=self._observed_chunk,
        )
        self._alarms_unreported = 0
        return chunk, report

    # ------------------------------------------------------------------ episode bookkeeping
    def reset(self) -> None:
        """Start a new episode: monitors, detectors, counters and the carried action are cleared."""
        self._chunk_index = -1
        self._step = 0
        self._n_chunks = 0
        self._n_holds = 0
        self._n_alarms = 0
        self._totals: Counter[str] = Counter()
        self._last_monitors = {}
        self._pending: tuple[ChunkReport, np.ndarray | None] | None = None
        self._alarms_unreported = 0
        self._observed_chunk = -1
        self._detector.reset()
        self._paper_cusum.reset()
        if self._enforcer is not None:
            self._enforcer.reset()
        if self._monitors is not None:
            self._monitors.reset()

    def episode_metrics(self) -> dict[str, float]:
        """Per-episode monitor values so far (same numbers as the offline `episode_metrics`)."""
        if self._pending is not None:
            self._observe_pending()
        return dict(self._monitors.values()) if self._monitors is not None else {}

    def summary(self) -> dict[str, Any]:
        if self._pending is not None:
            self._observe_pending()
        return {
            "steps": self._step,
            "chunks": self._n_chunks,
            "holds": self._n_holds,
            "alarms": self._n_alarms,
            "violations": dict(self._totals),
            "monitors": {k: _f(v) for k, v in self.episode_metrics().items()},
            "detector": self._detector_state(),
        }

    @property
    def last_action(self) -> np.ndarray | None:
        return None if self._enforcer is None else self._enforcer.last_action

    @property
    def dim(self) -> int | None:
        return self._dim

    @property
    def next_chunk(self) -> int:
        """The episode chunk index the next `step` / `enforce_chunk` / `hold` will report."""
        return self._chunk_index + 1

    # ------------------------------------------------------------------ internals
    def _init_dim(self, dim: int) -> None:
        self._dim = dim

    def _ensure_enforcer(self) -> Enforcer | None:
        if self._enforcer is not None:
            return self._enforcer
        if self._dim is None:
            return None
        contract = self.contract if self.contract is not None else _unbounded_contract(self._dim)
        self._enforcer = Enforcer(contract, self.mode, executed_steps=self.executed_steps)
        config = self._monitor_config or MonitorConfig.for_contract(contract)
        self._monitors = StreamingMonitors(config, self._dim)
        return self._enforcer

    def _detector_state(self) -> dict[str, Any]:
        d = self._detector
        return {
            "kind": "bernoulli_llr_cusum",
            "statistic": _f(d.statistic),
            "threshold": _f(d.threshold),
            "n_alarms": int(d.n_alarms),
            "arl0": _f(_llr_arl0(self.detector_config.alpha, self.detector_config.p1,
                                 self.detector_config.target_arl0)),
            "paper_cusum": _f(self._paper_cusum.statistic),
            "paper_alarms": int(self._paper_cusum.n_alarms),
        }


@functools.lru_cache(maxsize=32)
def _llr_alarm_units(p0: float, p1: float, target_arl0: float) -> int:
    # The threshold search solves a Markov chain per candidate: do it once per configuration.
    return int(BernoulliCUSUM.for_arl(p0, p1, target_arl0).lattice["alarm_units"])


@functools.lru_cache(maxsize=32)
def _llr_arl0(p0: float, p1: float, target_arl0: float) -> float:
    """The computed in-control ARL (steps) of the detector `_llr_cusum` builds."""
    return float(_llr_cusum(p0, p1, target_arl0).arl0)


def _llr_cusum(p0: float, p1: float, target_arl0: float) -> BernoulliCUSUM:
    """A fresh LLR CUSUM whose computed in-control ARL is >= target_arl0 steps."""
    return BernoulliCUSUM(p0, p1, _llr_alarm_units(float(p0), float(p1), float(target_arl0)))


def _is_valid_raw(arr: np.ndarray | None, dim: int | None) -> bool:
    return (
        arr is not None and arr.ndim == 2 and arr.shape[0] >= 1 and arr.shape[1] == dim
        and arr.dtype.kind in "iuf" and bool(np.isfinite(arr).all())
    )


def _has_finite_row(arr: np.ndarray | None, dim: int | None) -> bool:
    if arr is None or arr.ndim != 2 or arr.shape[1] != dim or arr.dtype.kind not in "iuf":
        return False
    return bool(np.isfinite(arr).all(axis=1).any())


def _as_array(chunk: Any) -> np.ndarray | None:
    """The chunk as an ndarray, or None when it cannot even be viewed as one (ragged lists etc.)."""
    if isinstance(chunk, np.ndarray):
        return chunk
    try:
        return np.asarray(chunk)
    except (ValueError, TypeError):
        return None


def _unbounded_contract(dim: int) -> Contract:
    """The contract of a monitor-only guard: no bounds, no velocity limit (validity checks only).

    Contract bounds must be finite, so "no bound" is ±1e30: far beyond any actuator, representable
    in float32 (so float32 chunks keep their dtype), and with room for the enforcer's tolerances.
    """
    big = np.full(dim, 1e30)
    return Contract(lower=-big, upper=big, max_delta=np.full(dim, np.inf), name="none",
                    metadata={"monitor_only": True})


def monitor_config_from_demos(episodes: Sequence[np.ndarray], contract: Contract) -> MonitorConfig:
    """Monitor thresholds derived from demonstrations, in the demos' own units.

    - velocity: the contract's per-joint max_delta;
    - jerk limit: the 99.9th percentile of the per-step L∞ third difference over the demos
      (the paper hand-picked 50 px for PushT and 0.5 for ALOHA);
    - stall threshold: a quarter of the median per-step L2 movement of the demos (the paper
      hand-picked 2 px and 0.01 rad).
    """
    jerks: list[np.ndarray] = []
    moves: list[np.ndarray] = []
    for ep in episodes:
        a = np.asarray(ep, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] < 2:
            continue
        d = np.diff(a, axis=0)
        moves.append(np.linalg.norm(d, axis=1))
        if a.shape[0] >= 4:
            jerks.append(np.abs(np.diff(a, n=3, axis=0)).max(axis=1))
    overrides: dict[str, Any] = {"name": contract.name}
    if jerks:
        jerk_limit = float(np.percentile(np.concatenate(jerks), 99.9))
        if jerk_limit > 0:
            overrides["jerk_limit"] = jerk_limit
    move = np.concatenate(moves) if moves else np.zeros(0)
    move = move[move > 0]
    if move.size:
        overrides["stall_threshold"] = float(0.25 * np.median(move))
    return MonitorConfig.from_max_delta(contract.max_delta, **overrides)


def calibrate_contract(
    episodes: Sequence[np.ndarray], **calibrate_kwargs: Any
) -> tuple[Contract, CalibrationReport]:
    """`calibrate()` plus the monitor thresholds derived from the same demos.

    The thresholds go into `contract.metadata["monitors"]` (a MonitorConfig dict), so a guard built
    later from the stored contract alone monitors with the same settings.
    """
    contract, report = calibrate(episodes, **calibrate_kwargs)
    config = monitor_config_from_demos(episodes, contract)
    metadata = dict(contract.metadata)
    metadata["monitors"] = config.to_dict()
    contract = dataclasses.replace(contract, metadata=metadata)
    report.detector_holdout = holdout_false_alarms(contract, [episodes[i] for i in report.holdout_episodes])
    return contract, report


def holdout_false_alarms(contract: Contract, episodes: Sequence[np.ndarray], chunk: int = 10) -> dict[str, Any] | None:
    """The change detector replayed on (successful, in-distribution) episodes: how many alarm.

    This is the detector's measured per-episode false-alarm rate. It is usually well above what the
    computed ARL promises, because consecutive actions are not independent.
    """
    if not episodes:
        return None
    guard = SafetyGuard(contract, "monitor")
    if guard.scorer is None:
        return None
    alarmed = 0
    for ep in episodes:
        guard.reset()
        a = np.asarray(ep, dtype=np.float64)
        fired = False
        for start in range(0, a.shape[0], chunk):
            fired |= guard.step(a[start:start + chunk])[1].alarm
        alarmed += int(fired)
    return {"episodes": len(episodes), "alarmed": alarmed, "rate": alarmed / len(episodes)}


__all__ = [
    "ChunkReport",
    "DetectorConfig",
    "NoSafeActionError",
    "SafetyGuard",
    "WIRE_VIOLATION_LIMIT",
    "calibrate_contract",
    "holdout_false_alarms",
    "monitor_config_from_demos",
]
