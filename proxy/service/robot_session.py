"""The transport seam: one robot session's guard, watchdog, holds, latching and events.

``SessionGateway.open(...)`` (gateway.py) turns a robot's arrival into a ``GuardedSession``;
the session answers each robot request. Neither knows anything of WebSockets, Starlette or how
bytes are framed: a transport (``transports/``) frames bytes and calls them, like openpi's
``WebsocketPolicyServer(policy)`` calls ``policy.infer``.

How to add a transport: ``transports/__init__.py``.

Watchdog (faults): no decoded answer within ``upstream_timeout`` (the deadline covers the exchange
*and* the decode of the answer, which yields to the event loop every few ms, so a huge answer
cannot push the hold past the deadline), upstream disconnected, an upstream error
(openpi: a text frame) or an invalid answer (undecodable, not a map, ``actions`` missing or not a
2-D numeric array) -> the robot gets ``SafetyGuard.hold`` with ``safety.fault``; the upstream
connection is dropped (a late answer would break one-in/one-out), a ``fault`` and an ``alarm``
event are raised and the fault **latches**: every later request is answered with a hold without
contacting the upstream until ``reset()`` (REST ``POST /v1/sessions/{id}/reset``) reconnects.
A chunk the guard itself holds (NaN/Inf, wrong shape, reject mode) is not a fault and does not latch.
``reset()`` reconnects *without* the session lock (a hung upstream can take the whole connect
timeout; robots keep getting latched holds at once) and takes it only to swap the connection in.
An observation carrying ``"reset": True`` starts a new guard episode; it does not clear a latch.

Holds never jump: each observation's ``obs[guard.state_key]`` (the robot's own current position,
when the contract names its key) is passed to the guard as ``current_state``. When no action has
been executed yet and no current state is known, the guard raises ``NoSafeActionError`` and the
robot gets ``NoSafeHold`` -> its protocol's error, never an invented pose.

openpi behaviours: the first answer of each upstream connection has its own, generous
deadline (``first_upstream_timeout``: model warm-up); an upstream *error* (openpi's traceback text
frame) is answered with a hold for the request in flight and then, on the robot's next request,
``UpstreamErrorRelayed`` carrying the upstream's text (the transport sends it as openpi does), unless
``hold_on_upstream_error``; holds carry the ``server_timing`` / ``policy_timing`` of the last real
answer; ``proxy_timing.prev_total_ms`` / ``prev_added_ms`` report the previous request's whole time in
the proxy, encode and send included (the openpi server's ``prev_total_ms`` convention).

Sample dispersion (``samples: N`` > 1, samples.py): the extra samples of each request are launched before the
robot's own exchange and collected after its answer (at most ``samples_wait`` s), then the robot's chunk is
enforced as with one sample; the response's ``safety.samples`` carries their cost and this chunk's dispersion,
``safety.sample_actions`` (H, N, D) the set. An extra sample never faults, holds or latches the session.

Over 400 lines: the request path, the watchdog and the holds share the session's state and are
read together; splitting them would scatter one invariant (one-in/one-out) over files.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from safecontract.proxy.guard import NoSafeActionError
from safecontract.proxy.reports import ChunkReport
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.events import EventBus
from safecontract.proxy.service.metrics import ProxyMetrics
from safecontract.proxy.service.robot_body import RobotBody
from safecontract.proxy.service.session import Session
from safecontract.proxy.service.upstream import (
    UpstreamClosed,
    UpstreamConnector,
    UpstreamError,
    UpstreamFault,
    check_response,
    metadata_horizon,
)

if TYPE_CHECKING:
    from safecontract.proxy.service.samples import ExtraSamples, SampleRound

log = logging.getLogger("safecontract.proxy")

# Violation records per audited event (counts are always complete): a calibrated contract flags ~alpha
# of frames, so most chunks carry some; 16 keeps the audit log at a few hundred bytes per chunk.
_EVENT_VIOLATION_LIMIT = 16



#: The largest observation value a recorded rollout keeps (elements): state vectors, keypoints; never images.
ROLLOUT_MAX_ELEMENTS = 4096


def finite_values(observation: Mapping[str, Any], keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The values of KEYS the robot sent that are non-empty finite numeric arrays, as float64 (others left out:
    nothing is invented)."""
    out: dict[str, np.ndarray] = {}
    for key in keys:
        value = observation.get(key)
        if value is None or isinstance(value, (str, bytes)):
            continue
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            continue
        if arr.size and np.isfinite(arr).all():
            out[key] = arr
    return out


def rollout_observation(observation: Mapping[str, Any], keys: tuple[str, ...]) -> dict[str, list[float]]:
    """The ``finite_values`` of KEYS with at most ``ROLLOUT_MAX_ELEMENTS`` elements, flattened to lists (what a
    recorded rollout keeps: ``--record-rollouts``)."""
    return {k: v.ravel().tolist() for k, v in finite_values(observation, keys).items()
            if v.size <= ROLLOUT_MAX_ELEMENTS}


class NoSafeHold(Exception):
    """A hold is needed and no safe action is known: the robot must get its protocol's error."""


class UpstreamErrorRelayed(NoSafeHold):
    """The upstream reported an error: the robot gets that text as its protocol's error (openpi: the
    traceback text frame, close 1011), as it would without the proxy."""

# The upstream's timing maps (openpi server / policy) a hold repeats from the last real answer.
_TIMING_KEYS = ("server_timing", "policy_timing")


@dataclass(frozen=True, slots=True)
class Answer:
    """One answered request. ``response`` goes to the robot; ``after_send`` monitors the chunk and
    publishes its events.

    response: the upstream's map (or, for a hold, a new one) with ``actions`` (H, D) (the
    upstream's float dtype), ``safety`` (report + ``session_id`` [+ ``raw_actions`` (H, D)]) and
    ``proxy_timing`` ``{upstream_ms, guard_ms, total_ms, added_ms}`` (total: request received ->
    response built, without the final encode and send).
    """

    response: dict[str, Any]
    report: ChunkReport               # what the guard returned (enforcement + the monitoring carried)
    enforcement_dict: dict[str, Any]  # report.enforcement.to_dict(), built once: in the response and the event
    raw: np.ndarray | None            # the upstream's chunk (None for a watchdog hold)
    enforced: np.ndarray
    timing: dict[str, float]
    fault: dict[str, Any] | None = None
    hold_source: str | None = None    # "guard" | "fault" | "latched" when the robot got a hold
    observed: bool = False            # the chunk is monitored in after_send (a hold is not)
    observation: RobotBody | None = None  # the robot's observation body, sampled for the dashboard's camera
    samples: dict[str, Any] | None = None  # sample dispersion: this chunk's cost and dispersion (safety["samples"])


class GuardedSession:
    """One robot session. Built by ``SessionGateway.open``; called by a transport."""

    def __init__(
        self,
        state: Session,
        *,
        hello: dict[str, Any],
        config: ProxyConfig,
        bus: EventBus,
        metrics: ProxyMetrics,
        connector: UpstreamConnector,
        on_close: Callable[[GuardedSession, str], None],
        clock: Callable[[], float] = time.perf_counter,
        extra_samples: ExtraSamples | None = None,
    ) -> None:
        self.state = state
        self._hello = hello
        self.config = config
        self.bus = bus
        self.metrics = metrics
        self.connector = connector
        self.clock = clock
        self._on_close = on_close
        self._reset_lock = asyncio.Lock()  # resets of this session, one at a time (never held by requests)
        guard = state.guard
        #: the observation key holding the robot's own position (contract ``state_key``), or None
        self.state_key: str | None = getattr(guard, "state_key", None)
        #: the observation keys the guard's monitor families read (their fitted parameters name them)
        self.observation_keys: tuple[str, ...] = guard.observation_keys
        #: sample dispersion's N − 1 extra upstream connections (samples.py), None when N = 1
        self.extra_samples = extra_samples
        if extra_samples is not None:
            state.samples = extra_samples.totals
        #: with --record-rollouts, the observation values each recorded chunk keeps: the state, what the fitted
        #: families read, and the keys the proxy was told to record
        self.rollout_keys: tuple[str, ...] = tuple(dict.fromkeys(
            (*(() if self.state_key is None else (self.state_key,)), *self.observation_keys,
             *self.config.rollout_keys))) if self.config.record_rollouts else ()
        #: the top-level observation values a door must hand ``answer`` (it reads nothing else)
        self.wanted_keys: tuple[str, ...] = tuple(dict.fromkeys(
            ("reset", *(() if self.state_key is None else (self.state_key,)), *self.observation_keys,
             *self.rollout_keys, *(() if extra_samples is None else ("seed",)))))
        # (guard chunk index, (N, H, D) samples, executed K) of the last chunk with samples: the per-chunk MMD's
        # previous set (the same chain the sample_dispersion family follows)
        self._sample_prev: tuple[int, np.ndarray, int] | None = None
        #: the last observation's ``obs[state_key]`` as (D,) float64, None when absent or unusable
        self.observed_state: np.ndarray | None = None
        self._rollout_observation: dict[str, list[float]] | None = None
        self._first_answer = True  # the next upstream answer is the connection's first (warm-up deadline)
        self._upstream_error: str | None = None  # an upstream error text to relay on the next request
        self._last_timing: dict[str, Any] = {}  # _TIMING_KEYS of the last real answer
        self._prev_timing: dict[str, float] = {}  # prev_total_ms / prev_added_ms of the last request
        self._observation_published_at = float("-inf")  # when a chunk event last carried the observation

    @property
    def id(self) -> str:
        return self.state.id

    def hello(self) -> dict[str, Any]:
        """The metadata for the robot: the upstream's, plus ``safety`` (session id, contract, mode, ...)."""
        return self._hello

    def robot_frame_rejected(self, message: str) -> None:
        """Count and log a robot frame the transport could not decode (it answers the error)."""
        self.metrics.malformed_frames.labels(side="robot").inc()
        log.warning("session %s: closing with error: %s", self.id, message)

    # ------------------------------------------------------------------ one request

    async def answer(self, observation: Mapping[str, Any], body: RobotBody, *, received_at: float) -> Answer:
        """The answer to one robot request (serialised against resets). Raises NoSafeHold.

        body: the robot's bytes and their codec; ``body.data`` goes upstream verbatim."""
        async with self.state.lock:
            return await self._answer(observation, body, received_at)

    async def _answer(self, observation: Mapping[str, Any], body: RobotBody, t0: float) -> Answer:
        s = self.state
        if observation.get("reset") is True and s.episode_chunks > 0:
            s.new_episode()  # an in-band episode start; the fault latch is NOT cleared
        self.observed_state = self._read_state(observation)
        self._rollout_observation = rollout_observation(observation, self.rollout_keys) if self.rollout_keys else None
        if self._upstream_error is not None:
            raise UpstreamErrorRelayed(self._upstream_error)
        if s.fault is not None:
            return self._hold(t0, s.fault, source="latched")

        upstream = s.upstream
        extra = self.extra_samples
        # The extra samples go out first, so they run in parallel with the robot's own exchange.
        rnd = await extra.launch(observation, body) if extra is not None and upstream is not None else None
        t_send = self.clock()
        try:
            if upstream is None:
                raise UpstreamClosed("upstream connection closed (code None)")
            # The deadline covers the answer's decode too (parse yields between bounded steps).
            deadline = self._deadline()
            async with asyncio.timeout(deadline):
                raw_answer = await upstream.exchange(body.data)
                t_recv = self.clock()
                response = await upstream.parse(raw_answer)
            problem = check_response(response)
            if problem is not None:
                raise UpstreamFault("invalid_response", f"upstream response is invalid: {problem}")
        except TimeoutError:
            return self._fault(t0, "timeout", f"upstream did not answer within {deadline:g} s", rnd)
        except UpstreamClosed as exc:
            return self._fault(t0, "disconnected", str(exc), rnd)
        except UpstreamFault as exc:
            if exc.detail is not None:
                log.error("session %s: upstream error frame: %.500s", s.id, exc.detail)
            if exc.kind == "invalid_response":
                self.metrics.malformed_frames.labels(side="upstream").inc()
            if exc.kind == "upstream_error" and not self.config.hold_on_upstream_error:
                self._upstream_error = exc.detail or exc.message
            return self._fault(t0, exc.kind, exc.message, rnd)
        self._first_answer = False

        raw: np.ndarray = response["actions"]
        samples = sample_cost = None
        if rnd is not None and extra is not None:
            # At most config.samples_wait s: the robot's answer never waits longer for the extra samples.
            samples, sample_cost = await extra.collect(rnd, np.asarray(raw, dtype=np.float64))
        t_guard = self.clock()
        try:
            # Enforcement only: monitors and change detection run after the send (after_send).
            enforced, report = s.guard.enforce_chunk(raw, current_state=self.observed_state, received_at=t0,
                                                     observation=self._monitored(observation), samples=samples)
        except NoSafeActionError as exc:
            raise NoSafeHold(f"no safe hold is possible: {exc}") from exc
        except Exception:
            log.exception("session %s: SafetyGuard.enforce_chunk failed", s.id)
            return self._fault(t0, "guard_error", "the safety guard failed on this chunk")
        t_guarded = self.clock()
        if raw.dtype.kind == "f" and enforced.dtype != raw.dtype:
            enforced = enforced.astype(raw.dtype)
        s.last_horizon = int(enforced.shape[0])
        s.last_dtype = raw.dtype
        self._last_timing = {k: response[k] for k in _TIMING_KEYS if k in response}
        enforcement_dict = report.enforcement.to_dict()
        timing = self._timing(t_recv - t_send, t_guarded - t_guard)
        out = dict(response)
        out["actions"] = enforced
        safety = {**enforcement_dict, **report.monitoring.to_dict(), "session_id": s.id}
        if raw.shape[:1] == enforced.shape[:1]:
            safety["raw_actions"] = raw  # same leading dimension: ActionChunkBroker slices it per step
        if samples is not None and sample_cost is not None:
            sample_cost = {**sample_cost, **self._dispersion(report, samples)}
            safety["samples"] = sample_cost
            if samples.shape[1] == enforced.shape[0]:  # (H, N, D): the broker slices it per step, like raw_actions
                safety["sample_actions"] = samples.transpose(1, 0, 2).astype(
                    raw.dtype if raw.dtype.kind == "f" else np.float64)
        out["safety"] = safety
        out["proxy_timing"] = timing
        self._finish_timing(timing, t0)
        held_source = "guard" if report.held else None
        self._account(safety, report.violations, held_source=held_source)
        # The dashboard camera hook: at most 2 per second per session, the chunk event also carries the
        # robot's observation bytes exactly as received (a reference, no copy, never decoded here); the
        # dashboard's child process decodes its camera frames and state (dashboard/translate.py).
        observation = None
        if t0 - self._observation_published_at >= 0.5:
            self._observation_published_at = t0
            observation = body
        return Answer(out, report, enforcement_dict, raw, enforced, timing, hold_source=held_source, observed=True,
                      observation=observation, samples=sample_cost)

    def _dispersion(self, report: ChunkReport, samples: np.ndarray) -> dict[str, float]:
        """This chunk's ``sample_dispersion_mmd`` / ``_entropy`` (monitors/sample_dispersion.py; NaN = none), on the
        chain of chunks the family follows: the previous set counts when it is the guard's previous chunk."""
        from safecontract.proxy.monitors.sample_dispersion import chunk_dispersion, dispersion_scale

        enf = report.enforcement
        config = self.state.guard.monitor_config
        if enf.raw is None or config is None:   # a chunk the guard could not use: the family skips it too
            self._sample_prev = None
            return {"sample_dispersion_mmd": float("nan"), "sample_dispersion_entropy": float("nan")}
        prev = self._sample_prev
        previous = prev[1] if prev is not None and prev[0] == enf.chunk - 1 else None
        values = chunk_dispersion(samples, previous, 0 if previous is None else prev[2],  # type: ignore[index]
                                  dispersion_scale(config, samples.shape[2]))
        self._sample_prev = (enf.chunk, samples, enf.executed_steps)
        return values

    def after_send(self, answer: Answer, *, received_at: float | None = None) -> None:
        """Monitors, p-values and the detector for the chunk just sent, then its events.

        received_at: the ``clock()`` when the request arrived (as given to ``answer``): the time from
        it to now (the send done) is the next response's ``proxy_timing.prev_total_ms``.

        The events (audit, metrics, dashboard) carry the chunk's complete report (its enforcement and
        its own monitoring); the robot's response carried enforcement and the monitors observed through
        the previous chunk, and learns about an alarm in the response after the chunk that raised it.
        """
        if received_at is not None:
            total_ms = (self.clock() - received_at) * 1e3
            self._prev_timing = {"prev_total_ms": total_ms,
                                 "prev_added_ms": total_ms - answer.response["proxy_timing"]["upstream_ms"]}
        report, timing, alarm = answer.report, answer.timing, False
        if answer.observed:
            t0 = self.clock()
            try:
                report = self.state.guard.observe(report)
            except Exception:  # monitoring must never take the session down
                log.exception("session %s: SafetyGuard.observe failed", self.id)
            else:
                timing = {**timing, "observe_ms": (self.clock() - t0) * 1e3}
                alarm = report.alarm  # an alarm fired on this very chunk
                self.state.alarms += alarm
        report_dict = {**answer.enforcement_dict, **report.monitoring.to_dict()}
        self.state.last_report = report_dict
        self._publish_chunk(answer, report, report_dict, timing, alarm)

    # ------------------------------------------------------------------ faults and holds

    def _fault(self, t0: float, kind: str, message: str, rnd: SampleRound | None = None) -> Answer:
        """Trip the watchdog: latch, drop the upstream, raise fault + alarm, answer with a hold."""
        s = self.state
        if rnd is not None and self.extra_samples is not None:
            self.extra_samples.abandon(rnd)   # the extra samples of a request the robot got no answer to
        chunk = s.guard.next_chunk  # the hold below is that chunk (the guard's per-episode index)
        # What the robot reads: no upstream address (the fault event and the log carry it).
        fault = {"kind": kind, "message": message, "latched": True, "chunk": chunk,
                 "session_chunks": s.chunks, "time": time.time()}
        s.fault = fault
        s.faults += 1
        if s.upstream is not None:
            s.upstream.drop()
        s.upstream = None
        if self._upstream_error is not None:
            log.error("session %s: upstream error: a hold now, the upstream's error on the next request", s.id)
        else:
            log.error("session %s: upstream fault (%s): %s; holding until POST /v1/sessions/%s/reset",
                      s.id, kind, message, s.id)
        self.bus.publish("fault", s.id, {"chunk": chunk, "kind": kind, "message": message, "upstream": s.upstream_url})
        self.bus.publish("alarm", s.id, {"chunk": chunk, "source": "fault", "detector": None,
                                         "message": f"{kind}: {message}"})
        s.alarms += 1
        try:
            return self._hold(t0, fault, source="fault")
        except NoSafeHold:
            if self._upstream_error is not None:  # no safe hold: the robot gets the upstream's error now
                raise UpstreamErrorRelayed(self._upstream_error) from None
            raise

    def _hold(self, t0: float, fault: dict[str, Any], *, source: str) -> Answer:
        s = self.state
        horizon = s.last_horizon or metadata_horizon(s.upstream_metadata) or self.config.hold_horizon
        reason = f"{'fault' if source == 'fault' else 'latched'}:{fault['kind']}"
        t_guard = self.clock()
        try:
            chunk, report = s.guard.hold(horizon, reason, fault=fault, current_state=self.observed_state)
        except ValueError as exc:  # NoSafeActionError, or a guard that cannot hold at all
            raise NoSafeHold(self._no_hold_message(fault["kind"])) from exc
        t_guarded = self.clock()
        chunk = chunk.astype(s.hold_dtype(), copy=False)
        enforcement_dict = report.enforcement.to_dict()
        timing = self._timing(0.0, t_guarded - t_guard)
        safety = {**enforcement_dict, **report.monitoring.to_dict(), "session_id": s.id}
        # The last real answer's timing keys: a robot that logs them (openpi examples do) keeps working.
        out = {**self._last_timing, "actions": chunk, "safety": safety, "proxy_timing": timing}
        self._finish_timing(timing, t0)
        self._account(safety, [], held_source=source)
        return Answer(out, report, enforcement_dict, None, chunk, timing, fault=fault, hold_source=source)

    def _deadline(self) -> float:
        """Seconds the next upstream answer may take: the first of a connection gets the warm-up deadline."""
        if self._first_answer:
            return max(self.config.first_upstream_timeout, self.config.upstream_timeout)
        return self.config.upstream_timeout

    def _timing(self, upstream_s: float, guard_s: float) -> dict[str, float]:
        """``proxy_timing`` (ms) without its totals: ``_finish_timing`` adds them last."""
        return {"upstream_ms": upstream_s * 1e3, "guard_ms": guard_s * 1e3, "total_ms": 0.0, "added_ms": 0.0,
                **self._prev_timing}

    def _finish_timing(self, timing: dict[str, float], t0: float) -> None:
        # total: request received -> response built; added: that, less the upstream exchange.
        timing["total_ms"] = (self.clock() - t0) * 1e3
        timing["added_ms"] = timing["total_ms"] - timing["upstream_ms"]

    def _no_hold_message(self, kind: str) -> str:
        if self.state.guard.contract is None:
            why = "the proxy is monitor-only and no chunk was executed yet"
        elif self.state_key is None:
            why = "no action was executed yet and the contract declares no state_key"
        else:
            why = f"no action was executed yet and the observation has no usable {self.state_key!r}"
        return f"upstream fault ({kind}) and no safe hold is possible: {why}"

    def _monitored(self, observation: Mapping[str, Any]) -> dict[str, np.ndarray] | None:
        """The values of ``observation_keys`` the robot sent, as finite float64 arrays (others left out), or
        None when the monitors read none. A monitor sees what the robot sent, never an invented value."""
        return finite_values(observation, self.observation_keys) if self.observation_keys else None

    def _read_state(self, observation: Mapping[str, Any]) -> np.ndarray | None:
        """``observation[state_key]`` as a finite (D,) float64 array, else None (nothing invented)."""
        if self.state_key is None:
            return None
        value = observation.get(self.state_key)
        if value is None:
            return None
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            return None
        dim = self.state.guard.dim
        if arr.ndim != 1 or arr.size == 0 or (dim is not None and arr.size != dim) or not np.isfinite(arr).all():
            return None
        return arr

    # ------------------------------------------------------------------ bookkeeping and events

    def _account(self, safety: dict[str, Any], violations: Any, *, held_source: str | None) -> None:
        s = self.state
        s.chunks += 1
        s.episode_chunks += 1
        s.last_report = safety
        if held_source is not None:
            s.holds += 1
        if violations:
            s.violations.update(safety["violation_counts"])

    def _publish_chunk(self, answer: Answer, report: ChunkReport, report_dict: dict[str, Any],
                       timing: dict[str, float], alarm: bool) -> None:
        """The chunk's events, after the response went out: the robot never waits for them."""
        sid = self.id
        chunk = report_dict["chunk"]
        event: dict[str, Any] = {"chunk": chunk, "raw": answer.raw, "enforced": answer.enforced, "report": report_dict,
                                 "proxy_timing": timing, "fault": answer.fault, "mode": self.state.mode}
        if answer.observation is not None:
            event["observation"] = answer.observation.event_value()  # {"codec", "bytes"}
        if self.rollout_keys:
            raw = answer.raw
            meta = self.state.upstream_metadata
            event["rollout"] = {
                "episode": self.state.episode, "policy": meta.get("policy") if isinstance(meta, Mapping) else None,
                "raw": raw.tolist() if raw is not None and np.isfinite(raw).all() else None,
                "executed": self.config.exec_steps, "observation": self._rollout_observation}
        if answer.samples is not None:
            event["samples"] = answer.samples
        self.bus.publish("chunk", sid, event)
        violations = report.violations
        if violations:
            self.bus.publish("violation", sid, {
                "chunk": chunk, "step_start": report_dict["step_start"], "counts": report_dict["violation_counts"],
                "total": len(violations), "violations": [v.to_dict() for v in violations[:_EVENT_VIOLATION_LIMIT]],
                "truncated": len(violations) > _EVENT_VIOLATION_LIMIT,
            })
        if answer.hold_source is not None:
            self.bus.publish("hold", sid, {"chunk": chunk, "reason": report_dict["hold_reason"],
                                           "source": answer.hold_source})
        if alarm:
            self.bus.publish("alarm", sid, {"chunk": chunk, "source": "detector",
                                            "detector": report_dict["detector"], "message": "change detector alarm"})

    # ------------------------------------------------------------------ reset and end

    async def reset(self) -> dict[str, Any]:
        """Clear a latched fault (reconnecting the upstream if needed) and start a new episode.

        Raises LookupError when the session has ended, UpstreamError when the upstream is still
        unreachable (the fault stays latched).
        """
        s = self.state
        async with self._reset_lock:
            for _attempt in range(2):
                if s.state != "active":
                    raise LookupError("the session has ended; the robot must reconnect")
                conn = None
                if s.upstream is None or not s.upstream.is_open:
                    # Slow (up to the connect timeout): without s.lock, so robots keep getting holds.
                    conn = await self.connector.connect(headers=None, path=s.path)
                async with s.lock:  # a request in flight finishes first (it is bounded by the deadline)
                    if s.state != "active" or (conn is None and (s.upstream is None or not s.upstream.is_open)):
                        if conn is not None:
                            conn.drop()
                        continue  # ended (raises above), or the connection broke while we waited
                    if conn is not None:
                        if s.upstream is not None:
                            s.upstream.drop()
                        s.upstream, s.upstream_metadata = conn, conn.metadata
                        self._first_answer = True
                    cleared = s.fault
                    s.fault = None
                    self._upstream_error = None  # the operator chose to go on: no error to relay
                    s.new_episode()
                    payload = {"cleared_fault": cleared, "reconnected": conn is not None, "episode": s.episode}
                    self.bus.publish("reset", s.id, payload)
                log.info("session %s: reset (cleared fault: %s, reconnected: %s)", s.id, cleared is not None,
                         conn is not None)
                return payload
            if s.state != "active":
                raise LookupError("the session has ended; the robot must reconnect")
            raise UpstreamError("the upstream connection broke again during the reset")

    async def close(self, reason: str) -> None:
        """The robot left: drop the upstream, close the session record, publish ``session_end``."""
        s = self.state
        if s.upstream is not None:
            s.upstream.drop()
        s.upstream = None
        if self.extra_samples is not None:
            self.extra_samples.close()
            t = self.extra_samples.totals
            log.info("session %s: %d samples per observation cost %d extra inferences; %d samples missing (%d late, "
                     "%d failed, %d skipped on a busy connection)", s.id, self.extra_samples.n, t["extra_inferences"],
                     t["missing"], t["late"], t["failed"], t["busy"])
        self._on_close(self, reason)
        self.bus.publish("session_end", s.id, {
            "reason": reason, "chunks": s.chunks, "holds": s.holds, "violations": sum(s.violations.values()),
            "alarms": s.alarms, "faulted": s.fault is not None,
            "duration_s": (s.ended_at or time.time()) - s.started_at, "summary": s.guard.summary(),
            "samples": None if self.extra_samples is None else self.extra_samples.summary(),
        })
