"""SafetyGuard: one robot session's contract, enforcement, monitors and alarm.

The guard is what the proxy runs on every action chunk, and what anyone can run in-process:

    guard = SafetyGuard.from_demos(demo_episodes, mode="clip")
    enforced, report = guard.step(chunk, current_state=obs["observation.state"])  # chunk: (H, D)

Invariants (for every mode, every input):
- `enforced` is a finite (H', D) float array (H' = H when the chunk had a valid shape, otherwise the
  horizon of the last good chunk, or 1): NaN, Inf, a wrong shape or a non-numeric dtype never pass.
- Only the contract's HARD tier changes actions (clip / scale / reject). The SOFT tier (conformal
  box, soft rate limits) is monitored: p-values, `soft_exceedances`, monitors and the alarm.
- A hold never jumps: it repeats the last executed action; before any action was executed it
  holds at `current_state` (the robot's position, read by the caller from
  `obs[guard.state_key]`, clipped to the hard bounds), and without one it raises
  `NoSafeActionError` (a ValueError) instead of inventing a pose. The service then fails the
  robot's session (text frame + close 1011). `current_state` is used for holds only: velocity
  limits start at the first executed action.
- Monitors and the alarm see the **raw** executed steps of each chunk (what the policy asked for),
  not the enforced ones; an invalid chunk updates nothing.
- The report's `to_dict()` holds only JSON/msgpack builtins (no ndarrays).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from safecontract.proxy import jit
from safecontract.proxy.calibration_report import CalibrationReport
from safecontract.proxy.chunk_report import WIRE_VIOLATION_LIMIT, ChunkReport, json_float
from safecontract.proxy.conformal import ConformalScorer
from safecontract.proxy.contract import Contract
from safecontract.proxy.enforce import Enforcer, NoSafeActionError
from safecontract.proxy.guard_alarms import DetectorConfig, GuardDetectors
from safecontract.proxy.guard_inputs import as_array, is_valid_raw, unbounded_contract
from safecontract.proxy.guard_kernels import CompiledObserver, compiled_observer
from safecontract.proxy.modes import check_mode
from safecontract.proxy.monitors import MonitorConfig, StreamingMonitors
from safecontract.proxy.violations import ViolationTable

_F64 = np.dtype(np.float64)


class SafetyGuard:
    """Contract + enforcement + streaming monitors + alarm for one robot session (one thread).

    contract: the contract to enforce, or None for monitor-only mode (nothing is enforced except
        that non-finite / wrongly shaped / non-numeric chunks are still replaced by a hold).
    mode: one of `safecontract.proxy.modes.MODES`.
    executed_steps: K, how many leading steps of each chunk the robot executes (openpi's
        ActionChunkBroker action_horizon). None = the whole chunk. Monitors, p-values, the alarm
        and the carried "last executed action" use only these K steps.
    monitor_config: thresholds for the streaming monitors (default: `contract.metadata["monitors"]`,
        else from the contract's soft velocity limit).
    scorer: conformal scorer for p-values (default: the contract's soft tier scorer, if any).
    detector: which alarm statistic raises alarms (default: the contract's calibrated one).
    backend: "auto" (default), "numpy" or "numba": who computes enforcement, monitors, p-values and the
        alarm (``safecontract.proxy.jit``; the outputs are the same, the compiled kernels are faster).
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
        backend: str = "auto",
    ) -> None:
        check_mode(mode)
        self.backend = jit.select(backend)
        if executed_steps is not None and executed_steps < 1:
            raise ValueError(f"executed_steps must be >= 1 or None; got {executed_steps}")
        if contract is None and mode != "monitor":
            raise ValueError("a guard without a contract can only run in 'monitor' mode")
        self.contract = contract
        self.mode = mode
        self.executed_steps = executed_steps
        self.detector_config = detector or DetectorConfig()
        soft = contract.soft if contract is not None else None
        if scorer is None and soft is not None:
            scorer = soft.scorer
        if monitor_config is None and contract is not None and "monitors" in contract.metadata:
            monitor_config = MonitorConfig.from_dict(contract.metadata["monitors"])
        self.scorer = scorer
        self._monitor_config = monitor_config
        self._soft = contract.soft_limits if contract is not None else None
        self._dim: int | None = contract.dim if contract is not None else None
        self._enforcer: Enforcer | None = None
        self._monitors: StreamingMonitors | None = None
        self._detectors = GuardDetectors(contract, self.detector_config)
        self._observer: CompiledObserver | bool | None = None  # built once the kernels are loaded; False = never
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
        beta: float = 0.05,
        mode: str = "clip",
        seed: int = 0,
        envelope: tuple[np.ndarray, np.ndarray] | None = None,
        executed_steps: int | None = None,
        name: str = "contract",
        state_key: str | None = None,
        backend: str = "auto",
        **calibrate_kwargs: Any,
    ) -> SafetyGuard:
        """Calibrate a contract from demonstration episodes ((T_i, D) arrays) and build a guard.

        The calibration report is available as `guard.calibration_report`.
        """
        check_mode(mode)
        contract, report = calibrate_contract(episodes, alpha=alpha, beta=beta, seed=seed, envelope=envelope,
                                              name=name, state_key=state_key, **calibrate_kwargs)
        guard = cls(contract, mode, executed_steps=executed_steps, detector=DetectorConfig(alpha=alpha),
                    backend=backend)
        guard.calibration_report = report
        return guard

    # ------------------------------------------------------------------ the hot path
    def step(self, chunk: Any, *, current_state: Any = None) -> tuple[np.ndarray, ChunkReport]:
        """Validate, enforce and monitor one chunk. chunk: (H, D) numeric, env units.

        Same as `enforce_chunk` followed by `observe`: the report is complete (this chunk's
        monitors, p-values and alarm). Raises NoSafeActionError as `enforce_chunk` does.
        """
        enforced, report = self.enforce_chunk(chunk, current_state=current_state)
        self.observe(report)
        self._alarms_unreported = 0  # delivered in this very report
        return enforced, report

    def enforce_chunk(self, chunk: Any, *, current_state: Any = None) -> tuple[np.ndarray, ChunkReport]:
        """The latency-critical half of `step`: validate and enforce; monitors are not updated yet.

        current_state: (D,) robot position (action units), used only if this chunk must be held
        before any action was executed; without it such a hold raises NoSafeActionError and the
        guard's state is unchanged. The report's monitors and detector show the state observed
        through the previous chunk (`observed_through_chunk`), its p-values are empty, and `alarm`
        is True when an alarm raised while observing an earlier chunk has not been reported yet.
        Call `observe(report)` before the next chunk.
        """
        t0 = time.perf_counter()
        if self._pending is not None:
            self._observe_pending()  # the caller skipped observe(): never lose a chunk's monitoring
        enforcer = self._enforcer
        if enforcer is not None and type(chunk) is np.ndarray and (
                fast := enforcer.enforce_fast(chunk, self._chunk_index + 1, self._step)) is not None:
            return self._fast_report(fast, t0)
        arr = chunk if type(chunk) is np.ndarray else as_array(chunk)
        enforcer = self._enforcer
        if enforcer is None:  # the first chunk of a guard (a monitor-only one learns D from it)
            if self._dim is None and arr is not None and arr.ndim == 2 and arr.shape[1] >= 1:
                self._dim = arr.shape[1]
            enforcer = self._ensure_enforcer()
            if enforcer is None:
                raise NoSafeActionError(
                    "first chunk is not a 2-D numeric (H, D) array and the guard has no contract to hold at")
        chunk_index = self._chunk_index + 1
        # The robot's position matters only to a hold before any executed action (Enforcer._hold_value).
        target = None if current_state is None or enforcer.has_history else self._state_target(current_state)
        result = enforcer.enforce(chunk, chunk_index, self._step, hold_target=target)  # may raise: nothing changed
        self._chunk_index = chunk_index
        enforced = result.actions
        horizon = enforced.shape[0]
        k = horizon if self.executed_steps is None else min(self.executed_steps, horizon)

        # Monitors see what the policy asked for whenever that is a usable array (also when the
        # chunk was rejected); an invalid chunk (NaN, shape, dtype) updates nothing.
        # (A chunk the enforcer did not hold was valid: finite, real-numeric, (H, D).)
        raw_ok = not result.held or (is_valid_raw(arr, self._dim) and arr.shape == enforced.shape)
        self._last_horizon = horizon
        self._step += k

        # Violations of steps the robot will not execute (index >= K) are not violations of the
        # robot's motion; they are counted apart. Whole-chunk records (shape, dtype) have index 0.
        table = result.violations  # sorted by step index: the executed ones come first
        n_table = len(table)
        executed = table.head(int(np.searchsorted(table.index, k))) if n_table and k < horizon else table
        counts = executed.counts()
        n_modified = result.n_modified
        if n_modified is None:
            n_modified = int(np.count_nonzero(result.modified))
        if not raw_ok:
            max_correction = float("nan")
        elif result.max_correction is not None:
            max_correction = result.max_correction
        elif n_modified:
            max_correction = float(np.abs(enforced - np.asarray(arr, dtype=np.float64)).max())
        else:
            max_correction = 0.0  # every step passed bit-identical
        report = self._report(chunk_index, k, horizon, result.held, result.hold_reason, n_modified, max_correction,
                              executed, counts, n_table - len(executed))
        whole = raw_ok and k == horizon and type(arr) is np.ndarray and arr.dtype == _F64  # asarray: a view anyway
        self._pending = (report, arr if whole else np.asarray(arr[:k], dtype=_F64) if raw_ok else None)
        if counts:
            totals = self._totals
            for kind, n in counts.items():  # (Counter.update's generic path costs more than this loop)
                totals[kind] = totals.get(kind, 0) + n
        self._n_holds += result.held
        report.guard_us = (time.perf_counter() - t0) * 1e6
        return enforced, report

    def _fast_report(self, fast: tuple[np.ndarray, np.ndarray, ViolationTable, dict[str, int], int, float],
                     t0: float) -> tuple[np.ndarray, ChunkReport]:
        """The rest of `enforce_chunk` after `Enforcer.enforce_fast` (a valid float chunk, never held):
        the same report and state updates as the general path, without its checks."""
        enforced, raw, table, counts, n_modified, max_correction = fast
        chunk_index = self._chunk_index = self._chunk_index + 1
        horizon = enforced.shape[0]
        k = horizon if self.executed_steps is None else min(self.executed_steps, horizon)
        self._last_horizon = horizon
        step_start = self._step
        self._step = step_start + k
        n_table = len(table)
        unexecuted = 0
        if n_table and k < horizon:  # records of steps the robot will not execute are counted apart
            table = table.head(int(np.searchsorted(table.index, k)))
            counts = table.counts()
            unexecuted = n_table - len(table)
        contract = self.contract
        report = ChunkReport(
            chunk_index, step_start, horizon, k, self.mode, contract.name if contract is not None else "none",
            False, None, n_modified,
            max_correction, table, counts, dict(self._last_monitors), [], self._detectors.state(),
            self._alarms_unreported > 0, 0.0, None, unexecuted, self._observed_chunk)
        self._alarms_unreported = 0
        self._pending = (report, raw if k == horizon else raw[:k])
        if counts:
            totals = self._totals
            for kind, n in counts.items():
                totals[kind] = totals.get(kind, 0) + n
        report.guard_us = (time.perf_counter() - t0) * 1e6
        return enforced, report

    def observe(self, report: ChunkReport) -> ChunkReport:
        """The monitoring half of `step`: streaming monitors, p-values, soft-tier exceedances and the
        alarm for the raw executed steps of the chunk `enforce_chunk` returned `report` for.
        Completes `report` in place (its `alarm` then means: an alarm fired on this chunk) and
        returns it. Idempotent; a report of an older chunk, or after `reset()`, is returned unchanged.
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
        soft_counts: dict[str, int] = {}
        if raw_exec is not None:
            self._last_monitors = self._monitors.update_valid(raw_exec) if self._monitors else {}
            observer = compiled_observer(self)
            if observer is not None:  # the same results, one compiled call (guard_kernels.py)
                p, soft_counts, alarm, self._soft_tail = observer.update(self._soft_tail, raw_exec)
            else:
                p = self.scorer.p_values(raw_exec) if self.scorer is not None else None
                soft_counts = self._soft.exceedances(self._soft_tail, raw_exec) if self._soft is not None else {}
                alarm = self._detectors.update(raw_exec, p)
                tail = raw_exec[-2:]
                self._soft_tail = np.concatenate((self._soft_tail, tail))[-2:] if self._soft_tail.size else tail
            p_values = [] if p is None else p.tolist()
        self._observed_chunk = report.chunk
        report.monitors = dict(self._last_monitors)
        report.p_values = p_values
        report.soft_exceedances = soft_counts
        report.detector = self._detectors.state()
        report.alarm = alarm
        report.observed_through_chunk = report.chunk
        report.observe_us = (time.perf_counter() - t0) * 1e6
        self._n_alarms += int(alarm)
        self._alarms_unreported += int(alarm)

    def hold(self, horizon: int | None = None, reason: str = "fault", fault: dict[str, Any] | None = None, *,
             current_state: Any = None) -> tuple[np.ndarray, ChunkReport]:
        """A hold chunk at the last executed action (watchdog path: upstream slow, dead or invalid).

        horizon: rows of the hold chunk (default: the last chunk's horizon). current_state: (D,)
        robot position, the hold target when nothing was executed yet; without it that case raises
        NoSafeActionError. Monitors are not updated: no policy output was seen.
        """
        if self._pending is not None:
            self._observe_pending()
        enforcer = self._ensure_enforcer()
        if enforcer is None:
            raise NoSafeActionError("cannot hold: a monitor-only guard that has seen no chunk knows no pose")
        h = int(horizon or self._last_horizon)
        chunk = enforcer.hold_chunk(h, enforcer.contract.dim, np.float64,
                                    hold_target=self._state_target(current_state))  # may raise: nothing changed
        if enforcer.last_action is None:
            enforcer.reset(chunk[0])  # the robot is told to stay where it is: that is now the executed action
        self._chunk_index += 1
        k = h if self.executed_steps is None else min(self.executed_steps, h)
        self._step += k
        self._n_holds += 1
        report = self._report(self._chunk_index, k, h, True, reason, h, float("nan"), ViolationTable.empty(), {},
                              fault=fault)
        return chunk, report

    # ------------------------------------------------------------------ episode bookkeeping
    def reset(self) -> None:
        """Start a new episode: monitors, alarm statistics, counters and the carried action are cleared."""
        self._chunk_index = -1
        self._step = 0
        self._n_holds = 0
        self._n_alarms = 0
        self._totals: Counter[str] = Counter()
        self._last_monitors = {}
        self._pending: tuple[ChunkReport, np.ndarray | None] | None = None
        self._alarms_unreported = 0
        self._observed_chunk = -1
        self._soft_tail = np.empty((0, self._dim or 0))
        self._detectors.reset()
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
            "chunks": self._chunk_index + 1,
            "holds": self._n_holds,
            "alarms": self._n_alarms,
            "violations": dict(self._totals),
            "monitors": {k: json_float(v) for k, v in self.episode_metrics().items()},
            "detector": self._detectors.state(),
        }

    @property
    def last_action(self) -> np.ndarray | None:
        return None if self._enforcer is None else self._enforcer.last_action

    @property
    def dim(self) -> int | None:
        return self._dim

    @property
    def state_key(self) -> str | None:
        """Observation key holding the robot's current position (action units), from the contract."""
        return None if self.contract is None else self.contract.state_key

    @property
    def next_chunk(self) -> int:
        """The episode chunk index the next `step` / `enforce_chunk` / `hold` will report."""
        return self._chunk_index + 1

    # ------------------------------------------------------------------ internals
    def _report(self, chunk: int, k: int, horizon: int, held: bool, reason: str | None, modified: int,
                max_correction: float, violations: ViolationTable, counts: dict[str, int],
                unexecuted_violations: int = 0, *,
                fault: dict[str, Any] | None = None) -> ChunkReport:
        # Positional, in ChunkReport's field order (half the cost of keywords; test_guard checks the order).
        report = ChunkReport(
            chunk, self._step - k, horizon, k, self.mode, self.contract.name if self.contract is not None else "none",
            held, reason, modified, max_correction, violations, counts, dict(self._last_monitors), [],
            self._detectors.state(), self._alarms_unreported > 0, 0.0, fault, unexecuted_violations,
            self._observed_chunk)
        self._alarms_unreported = 0
        return report

    def _state_target(self, current_state: Any) -> np.ndarray | None:
        """The robot's position as a hold target, or None when absent or unusable (not finite (D,))."""
        if current_state is None or self._dim is None:
            return None
        try:
            a = np.asarray(current_state, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            return None
        return a if a.shape == (self._dim,) and np.isfinite(a).all() else None

    def _ensure_enforcer(self) -> Enforcer | None:
        if self._enforcer is not None:
            return self._enforcer
        if self._dim is None:
            return None
        contract = self.contract if self.contract is not None else unbounded_contract(self._dim)
        # invent_first_hold=False: a hold before any executed action needs the robot's own position.
        self._enforcer = Enforcer(contract, self.mode, executed_steps=self.executed_steps, invent_first_hold=False,
                                  backend=self.backend)
        config = self._monitor_config or MonitorConfig.for_contract(contract)
        self._monitors = StreamingMonitors(config, self._dim, backend=self.backend)
        if self._soft_tail.shape[1] != self._dim:
            self._soft_tail = np.empty((0, self._dim))
        return self._enforcer


# Calibration helpers live in guard_calibration.py (they replay episodes through SafetyGuard);
# re-exported here because the service and the CLI import them from this module.
from safecontract.proxy.guard_calibration import (  # noqa: E402
    calibrate_contract,
    holdout_false_alarms,
    monitor_config_from_demos,
)

__all__ = [
    "WIRE_VIOLATION_LIMIT",
    "ChunkReport",
    "DetectorConfig",
    "NoSafeActionError",
    "SafetyGuard",
    "calibrate_contract",
    "holdout_false_alarms",
    "monitor_config_from_demos",
]
