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
- Monitors (every registered family, ``safecontract.proxy.monitors.base``) see each chunk as a
  ``ChunkView``: the raw executed steps, the whole raw chunk (its unexecuted tail too), the previous
  chunk, the robot's state given with the chunk and its arrival time.
- Reports are immutable (``safecontract.proxy.reports``): `enforce_chunk` returns this chunk's
  enforcement with the latest monitoring, `observe` a new report with this chunk's monitoring. A chunk
  whose `observe` the caller skipped is observed before the next chunk is enforced (or by `summary`),
  so monitoring never misses a chunk. Every `to_dict()` holds only JSON/msgpack builtins.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from safecontract.proxy import jit
from safecontract.proxy.alarm.detectors import DetectorConfig, GuardDetectors
from safecontract.proxy.alarm.observer import CompiledObserver, compiled_observer
from safecontract.proxy.contract.calibration_report import CalibrationReport
from safecontract.proxy.contract.conformal import ConformalScorer
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.enforcement.enforcer import Enforcer, NoSafeActionError
from safecontract.proxy.enforcement.modes import check_mode
from safecontract.proxy.enforcement.violations import ViolationTable
from safecontract.proxy.guard_inputs import as_array, is_valid_raw, unbounded_contract
from safecontract.proxy.monitors.base import RECORDS, ChunkView, MonitorSet
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.reports import (
    WIRE_VIOLATION_LIMIT,
    ChunkReport,
    EnforcementReport,
    MonitoringReport,
    json_float,
)

_F64 = np.dtype(np.float64)


class SafetyGuard:
    """Contract + enforcement + streaming monitors + alarm for one robot session (one thread).

    contract: the contract to enforce, or None for monitor-only mode (nothing is enforced except
        that non-finite / wrongly shaped / non-numeric chunks are still replaced by a hold).
    mode: a registered mode (`safecontract.proxy.enforcement.modes.mode_names()`).
    executed_steps: K, how many leading steps of each chunk the robot executes (openpi's
        ActionChunkBroker action_horizon). None = the whole chunk. Monitors, p-values, the alarm
        and the carried "last executed action" use only these K steps.
    monitor_config: thresholds for the streaming monitors (default: `contract.metadata["monitors"]`,
        else from the contract's soft velocity limit).
    monitor_families: registry names of the monitor families to run (None = every registered one).
    monitor_params: the families' fitted parameters by name (default: ``contract.metadata["monitor_params"]``).
    scorer: conformal scorer for p-values (default: the contract's soft tier scorer, if any).
    detector: which alarm statistic raises alarms (default: the contract's calibrated one).
    backend: "auto" (default), "numpy" or "numba": who computes enforcement, monitors, p-values and the
        alarm (``safecontract.proxy.jit``; the outputs are the same, the compiled kernels are faster).
    samples: N, how many samples of each chunk the caller gives (``enforce_chunk(samples=)``, the proxy's
        ``samples: N``); 1 = none, and the families that read them (``needs`` "samples") stay idle.
    """

    def __init__(
        self,
        contract: Contract | None,
        mode: str = "clip",
        *,
        executed_steps: int | None = None,
        monitor_config: MonitorConfig | None = None,
        monitor_families: Sequence[str] | None = None,
        monitor_params: Mapping[str, Mapping[str, Any]] | None = None,
        scorer: ConformalScorer | None = None,
        detector: DetectorConfig | None = None,
        backend: str = "auto",
        samples: int = 1,
    ) -> None:
        check_mode(mode)
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
        self.samples = samples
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
        self._monitor_families = None if monitor_families is None else tuple(monitor_families)
        if monitor_params is None and contract is not None:
            monitor_params = contract.metadata.get("monitor_params")
        self._monitor_params = monitor_params
        self._soft = contract.soft_limits if contract is not None else None
        self._dim: int | None = contract.dim if contract is not None else None
        self._contract_name = contract.name if contract is not None else "none"
        self._enforcer: Enforcer | None = None
        self._monitors: MonitorSet | None = None
        self._detectors = GuardDetectors(contract, self.detector_config)
        self._observer: CompiledObserver | bool | None = None  # built once the kernels are loaded; False = never
        self._last_horizon = 1
        #: the calibration report when the guard was built by `from_demos`, else None
        self.calibration_report: CalibrationReport | None = None
        self.reset()

    # ------------------------------------------------------------------ construction helpers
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
    def step(self, chunk: Any, *, current_state: Any = None, received_at: float | None = None,
             observation: Mapping[str, np.ndarray] | None = None,
             samples: np.ndarray | None = None) -> tuple[np.ndarray, ChunkReport]:
        """Validate, enforce and monitor one chunk. chunk: (H, D) numeric, env units.

        `enforce_chunk` followed by `observe`: the report carries this chunk's monitors, p-values and
        alarm (also an earlier chunk's alarm no report carried yet; an alarm it reports is not reported again).
        Raises NoSafeActionError as `enforce_chunk` does.
        """
        enforced, enforcement = self._enforce(chunk, current_state, received_at, observation, samples)
        monitoring = self._observe(enforcement)
        if self._alarms_unreported > monitoring.alarm:
            # an earlier chunk whose observe() was skipped alarmed when _enforce caught it up: say so now
            monitoring = monitoring._replace(alarm=True)
            self._last_observed = (enforcement, monitoring)
        self._alarms_unreported = 0  # delivered in this very report
        return enforced, ChunkReport(enforcement, monitoring)

    def enforce_chunk(self, chunk: Any, *, current_state: Any = None, received_at: float | None = None,
                      observation: Mapping[str, np.ndarray] | None = None,
                      samples: np.ndarray | None = None) -> tuple[np.ndarray, ChunkReport]:
        """The latency-critical half of `step`: validate and enforce; monitors are not updated yet.

        current_state: (D,) robot position (action units, ``obs[guard.state_key]``): the hold target if
        this chunk must be held before any action was executed (without it such a hold raises
        NoSafeActionError and the guard's state is unchanged), and what monitors see as the chunk's
        state. received_at: the request's arrival (``time.perf_counter`` seconds), for monitors.
        observation: the robot's values of ``observation_keys`` at this request (float64 arrays), for monitors.
        samples: (N, H, D) float64, the policy's N answers to this observation (``samples[0]`` = this chunk,
        missing ones NaN), for monitors (``ChunkView.samples``); None = one sample only.
        The report's monitoring part is the state observed through the previous chunk (monitors and
        detector; no p-values or soft-tier counts: those are per chunk); its `alarm` is True when an alarm
        raised while observing an earlier chunk has not been reported yet. Pass the report to `observe`
        after the send.
        """
        enforced, enforcement = self._enforce(chunk, current_state, received_at, observation, samples)
        return enforced, self._issue(enforcement)

    def _enforce(self, chunk: Any, current_state: Any, received_at: float | None,
                 observation: Mapping[str, np.ndarray] | None,
                 samples: np.ndarray | None = None) -> tuple[np.ndarray, EnforcementReport]:
        """`enforce_chunk` up to its report: the enforced chunk and this chunk's EnforcementReport (state updated)."""
        t0 = time.perf_counter()
        if self._unobserved is not None:
            self._observe(self._unobserved)  # the caller skipped observe(): never lose a chunk's monitoring
        enforcer = self._enforcer
        if enforcer is not None and type(chunk) is np.ndarray and (
                fast := enforcer.enforce_fast(chunk, self._chunk_index + 1, self._step)) is not None:
            return self._fast_enforcement(fast, t0, current_state, received_at, observation, samples)
        arr = chunk if type(chunk) is np.ndarray else as_array(chunk)
        if enforcer is None:  # the first chunk of a guard (a monitor-only one learns D from it)
            if self._dim is None and arr is not None and arr.ndim == 2 and arr.shape[1] >= 1:
                self._dim = arr.shape[1]
            enforcer = self._ensure_enforcer()
            if enforcer is None:
                raise NoSafeActionError(
                    "first chunk is not a 2-D numeric (H, D) array and the guard has no contract to hold at")
        chunk_index = self._chunk_index + 1
        state = self._state_target(current_state)
        # The robot's position matters to a hold before any executed action (Enforcer._hold_value).
        target = None if enforcer.has_history else state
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
        step_start = self._step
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
        self._count(counts)
        self._n_holds += result.held
        raw = np.asarray(arr, dtype=_F64) if raw_ok else None
        enforcement = EnforcementReport(
            chunk_index, step_start, horizon, k, self.mode, self._contract_name, result.held, result.hold_reason,
            n_modified, max_correction, executed, counts, n_table - len(executed),
            (time.perf_counter() - t0) * 1e6, None, raw, state, received_at, observation, samples)
        return enforced, enforcement

    def _fast_enforcement(self, fast: tuple[np.ndarray, np.ndarray, ViolationTable, dict[str, int], int, float],
                          t0: float, current_state: Any, received_at: float | None,
                          observation: Mapping[str, np.ndarray] | None,
                          samples: np.ndarray | None = None) -> tuple[np.ndarray, EnforcementReport]:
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
        if counts:
            self._count(counts)
        state = None if current_state is None else self._state_target(current_state)
        enforcement = EnforcementReport(
            chunk_index, step_start, horizon, k, self.mode, self._contract_name, False, None, n_modified,
            max_correction, table, counts, unexecuted, (time.perf_counter() - t0) * 1e6, None, raw, state,
            received_at, observation, samples)
        return enforced, enforcement

    def observe(self, report: ChunkReport) -> ChunkReport:
        """The monitoring half of `step`: every monitor family, p-values, soft-tier exceedances and the
        alarm for the chunk `enforce_chunk` returned `report` for.

        Returns a new report: the same enforcement, this chunk's monitoring (its `alarm`: an alarm fired
        on this chunk). Observing the same report again returns the same result; a report of a chunk
        that is already observed (or from before `reset()`) is returned unchanged.
        """
        enforcement = report.enforcement
        if self._unobserved is enforcement:
            return ChunkReport(enforcement, self._observe(enforcement))
        last = self._last_observed
        if last is not None and last[0] is enforcement:
            return ChunkReport(enforcement, last[1])
        return report

    def _issue(self, enforcement: EnforcementReport, *, observable: bool = True) -> ChunkReport:
        """The report `enforce_chunk` / `hold` returns: this enforcement with the latest monitoring,
        whose alarm flag says whether an alarm is still unreported. An observable chunk (every chunk the
        policy sent; not a watchdog hold) is the one `observe` takes next."""
        unreported = self._alarms_unreported > 0
        self._alarms_unreported = 0
        m = self._monitoring  # the state through the last observed chunk; p-values and soft counts were its own
        monitoring = MonitoringReport(m.observed_through_chunk, m.monitors, [], m.detector, unreported, {})
        if observable:
            self._unobserved = enforcement
        return ChunkReport(enforcement, monitoring)

    def _observe(self, enforcement: EnforcementReport) -> MonitoringReport:
        """Monitor one chunk (its raw executed steps; an unusable chunk updates nothing) and remember it."""
        t0 = time.perf_counter()
        self._unobserved = None
        raw = enforcement.raw
        if raw is None:  # NaN, a wrong shape or dtype: nothing the policy asked for can be monitored
            self._prev_raw, self._prev_executed = None, 0  # the next chunk has no usable predecessor to compare
            monitoring = MonitoringReport(enforcement.chunk, self._monitoring.monitors, [], self._detectors.state(),
                                          False, {}, (time.perf_counter() - t0) * 1e6)
        else:
            k = enforcement.executed_steps
            raw_exec = raw if k == raw.shape[0] else raw[:k]
            view = ChunkView(raw_exec, raw, self._prev_raw, self._prev_executed, enforcement.state,
                             enforcement.step_start, enforcement.chunk, enforcement.received_at,
                             enforcement.observation, enforcement.samples)
            self._prev_raw, self._prev_executed = raw, k
            monitors = self._monitors.update(view) if self._monitors is not None else {}
            observer = compiled_observer(self)
            if observer is not None:  # the same results, one compiled call (alarm/observer.py)
                p, soft_counts, alarm, self._soft_tail = observer.update(self._soft_tail, raw_exec)
            else:
                p = self.scorer.p_values(raw_exec) if self.scorer is not None else None
                soft_counts = self._soft.exceedances(self._soft_tail, raw_exec) if self._soft is not None else {}
                alarm = self._detectors.update(raw_exec, p)
                tail = raw_exec[-2:]
                self._soft_tail = np.concatenate((self._soft_tail, tail))[-2:] if self._soft_tail.size else tail
            if self._detectors.policy is not None:  # the alarm calibrated on the policy's own rollouts
                alarm = self._detectors.update_policy(monitors) or alarm
            self._n_alarms += int(alarm)
            self._alarms_unreported += int(alarm)
            monitoring = MonitoringReport(enforcement.chunk, monitors, [] if p is None else p.tolist(),
                                          self._detectors.state(), alarm, soft_counts,
                                          (time.perf_counter() - t0) * 1e6)
        self._monitoring = monitoring
        self._last_observed = (enforcement, monitoring)
        return monitoring

    def hold(self, horizon: int | None = None, reason: str = "fault", fault: dict[str, Any] | None = None, *,
             current_state: Any = None) -> tuple[np.ndarray, ChunkReport]:
        """A hold chunk at the last executed action (watchdog path: upstream slow, dead or invalid).

        horizon: rows of the hold chunk (default: the last chunk's horizon). current_state: (D,)
        robot position, the hold target when nothing was executed yet; without it that case raises
        NoSafeActionError. Monitors are not updated: no policy output was seen.
        """
        t0 = time.perf_counter()
        if self._unobserved is not None:
            self._observe(self._unobserved)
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
        step_start = self._step
        self._step += k
        self._n_holds += 1
        self._prev_raw, self._prev_executed = None, 0  # held steps ran between: the last plan no longer lines up
        enforcement = EnforcementReport(
            self._chunk_index, step_start, h, k, self.mode, self._contract_name, True, reason, h, float("nan"),
            ViolationTable.empty(), {}, 0, (time.perf_counter() - t0) * 1e6, fault)
        return chunk, self._issue(enforcement, observable=False)

    # ------------------------------------------------------------------ episode bookkeeping
    def reset(self) -> None:
        """Start a new episode: monitors, alarm statistics, counters and the carried action are cleared."""
        self._chunk_index = -1
        self._step = 0
        self._n_holds = 0
        self._n_alarms = 0
        self._totals: Counter[str] = Counter()
        self._unobserved: EnforcementReport | None = None  # the chunk observe() takes next
        self._last_observed: tuple[EnforcementReport, MonitoringReport] | None = None
        self._prev_raw: np.ndarray | None = None  # the last observed chunk's raw (H, D), for monitors
        self._prev_executed = 0
        self._alarms_unreported = 0
        self._soft_tail = np.empty((0, self._dim or 0))
        self._detectors.reset()
        self._monitoring = MonitoringReport(-1, {}, [], self._detectors.state(), False, {})
        if self._enforcer is not None:
            self._enforcer.reset()
        if self._monitors is not None:
            self._monitors.reset()

    def episode_metrics(self) -> dict[str, float]:
        """Per-episode values of every monitor family so far (as their offline metrics)."""
        if self._unobserved is not None:
            self._observe(self._unobserved)
        return dict(self._monitors.values()) if self._monitors is not None else {}

    def summary(self) -> dict[str, Any]:
        """The episode so far: steps, chunks, holds, alarms, violation totals, monitors, detector state."""
        if self._unobserved is not None:
            self._observe(self._unobserved)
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
    def monitor_config(self) -> MonitorConfig | None:
        """The thresholds the monitor families run with (None before the first chunk built them)."""
        return None if self._monitors is None else self._monitors.config

    @property
    def observation_keys(self) -> tuple[str, ...]:
        """The observation keys the monitor families read (from their fitted parameters): what a caller
        passes as ``observation`` with each chunk. Empty when no family reads any."""
        if self._monitors is None:
            self._ensure_enforcer()
        return () if self._monitors is None else self._monitors.observation_keys

    @property
    def next_chunk(self) -> int:
        """The episode chunk index the next `step` / `enforce_chunk` / `hold` will report."""
        return self._chunk_index + 1

    # ------------------------------------------------------------------ internals
    def _count(self, counts: dict[str, int]) -> None:
        totals = self._totals
        for kind, n in counts.items():  # (Counter.update's generic path costs more than this loop)
            totals[kind] = totals.get(kind, 0) + n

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
        self._enforcer = Enforcer(contract, self.mode, executed_steps=self.executed_steps, backend=self.backend)
        config = self._monitor_config or MonitorConfig.for_contract(contract)
        # Every chunk executed to its end (no executed_steps) leaves no unexecuted tail: families that read
        # one would never see evidence, so they stay idle (the same values, none of the cost).
        # Without samples (N = 1) the families that read them stay idle too.
        records = tuple(r for r in RECORDS if (r != "tail" or self.executed_steps is not None)
                        and (r != "samples" or self.samples > 1))
        self._monitors = MonitorSet(config, self._dim, backend=self.backend, families=self._monitor_families,
                                    params=self._monitor_params, records=records)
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
    "EnforcementReport",
    "MonitoringReport",
    "NoSafeActionError",
    "SafetyGuard",
    "calibrate_contract",
    "holdout_false_alarms",
    "monitor_config_from_demos",
]
