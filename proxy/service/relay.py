"""The robot <-> policy relay: openpi WebSocket protocol on both sides, SafetyGuard in between.

Per robot connection (``Relay.handle``):

1. Optional robot token check (``--require-robot-token``): HTTP 401 on the upgrade if wrong.
2. Resolve the contract (latest stored version of ``--contract NAME``, or the file), open **one**
   upstream connection (``compression=None``; keepalive pings **disabled**, because an openpi
   server blocked in ``infer()`` cannot pong and would be killed; the watchdog deadline replaces
   them) and read its metadata frame. If the upstream cannot be reached the upgrade is refused with
   HTTP 503 (a robot must never start moving on proxy-invented actions).
3. Send the upstream's metadata plus ``"safety": {session_id, contract, contract_version, mode,
   proxy_version, exec_steps, upstream_timeout_s, monitor_only[, warning]}``.
4. Strict one-in/one-out. Each robot frame is validated with ``safecontract.wire.msgpack_numpy.unpackb``;
   a malformed one gets a short text frame and close 1011 (only that connection). Valid frames are
   forwarded **byte for byte**. The upstream's answer is validated, ``SafetyGuard.step`` runs on
   ``actions``, and the robot receives the upstream's dict with ``actions`` replaced by the enforced
   chunk (the upstream's float dtype), ``safety`` = ``ChunkReport.to_dict()`` + ``raw_actions``
   ((H, D), same leading dimension, so ActionChunkBroker slices it per step) and ``proxy_timing`` =
   ``{upstream_ms, guard_ms, total_ms}`` (``total_ms``: robot frame received -> response built,
   i.e. without the final encode and send).

Watchdog (faults): no answer within ``--upstream-timeout``, upstream disconnected, an upstream text
frame (its error) or an invalid answer (undecodable, not a map, ``actions`` missing or not a 2-D
numeric array) -> the robot gets ``SafetyGuard.hold`` (the last safe action repeated; before any
chunk, the guard's documented first-chunk rule) with ``safety.fault``; the upstream connection is
dropped (a late answer would break one-in/one-out), a ``fault`` and an ``alarm`` event are raised
and the fault **latches**: every later request is answered with a hold without contacting the
upstream, even if it comes back, until ``POST /v1/sessions/{id}/reset`` reconnects and clears it.
A chunk the guard itself holds (NaN/Inf, wrong shape, reject mode) is not a fault and does not latch.
An observation carrying ``"reset": True`` (our sim robots send it at an episode start) starts a new
guard episode on the same connection; it does not clear a latched fault.
Without ``--require-robot-token`` a robot's ``Authorization`` header is passed on to the upstream
(hosted policy endpoints use it); with it, the header is the proxy's token and is not passed on.
The robot-facing socket is served by uvicorn, whose protocol layer answers robot pings while the
relay awaits the upstream.
"""

from __future__ import annotations

import asyncio
import urllib.parse
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import websockets
from starlette.responses import PlainTextResponse
from starlette.websockets import WebSocket, WebSocketDisconnect
from websockets.asyncio.client import ClientConnection, connect
from websockets.protocol import State

from safecontract._version import __version__
from safecontract.wire import msgpack_numpy as wire
from safecontract.proxy.contract import Contract
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.service.auth import AuthResult, Authenticator
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.events import EventBus
from safecontract.proxy.service.metrics import ProxyMetrics
from safecontract.proxy.service.session import Session, SessionRegistry, new_session_id

log = logging.getLogger("safecontract.proxy")

MONITOR_ONLY_WARNING = (
    "NO CONTRACT CONFIGURED: monitor-only mode. Actions are NOT bounded or rate-limited; only "
    "NaN/Inf/wrongly shaped chunks and upstream faults are replaced by holds. Start the proxy with "
    "--contract NAME_OR_FILE to enforce a contract."
)
# Violation records per audited event (counts are always complete): a calibrated contract flags ~alpha
# of frames, so most chunks carry some; 16 keeps the audit log at a few hundred bytes per chunk.
_EVENT_VIOLATION_LIMIT = 16


class UpstreamError(Exception):
    """The upstream could not be reached or spoke nonsense while connecting."""


class ContractSource:
    """Resolves the contract of a new connection: a stored name (latest version) or a file."""

    def __init__(self, spec: str | None, store: Any) -> None:
        self.spec = spec
        self._store = store
        self._file_contract: Contract | None = None
        self.kind = "none"
        self.pending = False  # a stored-contract name that did not exist at start-up
        if spec is None:
            return
        record = store.get_contract(spec)
        if record is not None:
            Contract.from_dict(record.body)  # fail at startup, not at the first robot
            self.kind = "store"
            return
        from pathlib import Path

        path = Path(spec).expanduser()
        if path.is_file():
            self._file_contract = Contract.load(path)
            self.kind = "file"
            return
        if path.suffix == ".json" or "/" in spec or "\\" in spec:
            raise ValueError(f"--contract {spec!r}: no such contract file")
        # A name that is not stored yet: robots are refused (503) until someone stores it with
        # PUT /v1/contracts/NAME or POST /v1/contracts/NAME/calibrate. Never unbounded meanwhile.
        self.kind = "store"
        self.pending = True
        log.warning(
            "contract %r is not in the store yet: robot connections are refused until it is stored "
            "(PUT /v1/contracts/%s or POST /v1/contracts/%s/calibrate)", spec, spec, spec,
        )

    def resolve(self) -> tuple[Contract | None, str | None, int | None]:
        """(contract, name, version) for a new session; (None, None, None) in monitor-only mode."""
        if self.kind == "none":
            return None, None, None
        if self.kind == "file":
            assert self._file_contract is not None
            return self._file_contract, self._file_contract.name, None
        record = self._store.get_contract(self.spec)
        if record is None:
            if self.pending:
                raise LookupError(f"contract {self.spec!r} has not been stored yet (calibrate or PUT it first)")
            raise LookupError(f"contract {self.spec!r} is no longer in the store")
        return Contract.from_dict(record.body), record.name, record.version


class Relay:
    """The WebSocket endpoint. One instance per app; one ``handle`` call per robot connection."""

    def __init__(
        self,
        config: ProxyConfig,
        *,
        bus: EventBus,
        metrics: ProxyMetrics,
        registry: SessionRegistry,
        contracts: ContractSource,
        auth: Authenticator,
    ) -> None:
        self.config = config
        self.bus = bus
        self.metrics = metrics
        self.registry = registry
        self.contracts = contracts
        self.auth = auth
        self.limits = wire.WireLimits(max_frame_bytes=config.max_frame_bytes)
        self._background: set[asyncio.Task[Any]] = set()
        self.clock: Callable[[], float] = time.perf_counter

    # ------------------------------------------------------------------ upstream

    def upstream_url(self, path: str | None = None) -> str:
        """The upstream URL for a robot that connected on ``path``.

        The robot's path is appended to the upstream base URL, so one proxy can front a policy
        server that serves several policies by path (`safecontract policy-server --policy A
        --policy B`). A robot on "/" gets the upstream URL unchanged (openpi accepts any path).
        """
        base = self.config.upstream
        if not path or path == "/":
            return base
        # Starlette hands us the decoded path: quote it again (spec characters like + : = , stay).
        return base.rstrip("/") + "/" + urllib.parse.quote(path.lstrip("/"), safe="/:+=,@~!$&'()*;")

    async def connect_upstream(self, headers: dict[str, str] | None = None,
                               path: str | None = None) -> tuple[ClientConnection, dict[str, Any]]:
        """Open the upstream connection and read its metadata frame (bounded by the connect timeout)."""
        cfg = self.config
        url = self.upstream_url(path)
        try:
            async with asyncio.timeout(cfg.upstream_connect_timeout):
                conn = await connect(
                    url,
                    compression=None,
                    max_size=cfg.max_frame_bytes,
                    ping_interval=None,  # see module docstring: a busy openpi server cannot pong
                    open_timeout=cfg.upstream_connect_timeout,
                    close_timeout=1.0,
                    additional_headers=headers,
                    proxy=None,  # the policy server is addressed directly; never via HTTP(S)_PROXY
                )
                try:
                    first = await conn.recv()
                except BaseException:
                    await conn.close()
                    raise
        except TimeoutError as exc:
            raise UpstreamError(f"upstream {url} did not connect and send metadata within {cfg.upstream_connect_timeout:g} s") from exc
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise UpstreamError(f"cannot connect to upstream {url}: {type(exc).__name__}") from exc
        if isinstance(first, str):
            self._drop(conn)
            raise UpstreamError("upstream sent a text frame instead of its metadata")
        try:
            metadata = wire.unpackb(first, limits=self.limits)
        except wire.DecodeError as exc:
            self._drop(conn)
            raise UpstreamError(f"upstream metadata frame is invalid: {exc.reason}") from exc
        if not isinstance(metadata, dict):
            self._drop(conn)
            raise UpstreamError("upstream metadata frame is not a map")
        return conn, metadata

    def _drop(self, conn: ClientConnection | None) -> None:
        """Close an upstream connection in the background (its close handshake may hang)."""
        if conn is None:
            return

        async def _close() -> None:
            try:
                await conn.close()
            except Exception:  # already broken: nothing more to do
                pass

        task = asyncio.get_running_loop().create_task(_close())
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    # ------------------------------------------------------------------ connection handling

    async def _deny(self, websocket: WebSocket, status: int, message: str, reason: str) -> None:
        self.metrics.rejected_connections.labels(reason=reason).inc()
        try:
            await websocket.send_denial_response(PlainTextResponse(message + "\n", status_code=status))
        except RuntimeError:  # an ASGI server without the denial-response extension: plain refusal
            await websocket.close(code=1008)

    async def handle(self, websocket: WebSocket) -> None:
        """Serve one robot connection until it closes."""
        cfg = self.config
        header = websocket.headers.get("authorization")
        if cfg.require_robot_token:
            result = self.auth.check_robot(header)
            if result is not AuthResult.OK:
                self.metrics.auth_failures.labels(surface="ws", reason=result.value).inc()
                await self._deny(websocket, 401, "unauthorized: send 'Authorization: Api-Key <token>'", "auth")
                return
            header = None  # our token is not the upstream's business
        try:
            # A SQLite read + contract parse (calibrated contracts carry ~100 kB of scores): off the loop.
            contract, contract_name, contract_version = await asyncio.to_thread(self.contracts.resolve)
        except (LookupError, ValueError) as exc:
            log.error("refusing robot connection: %s", exc)
            await self._deny(websocket, 503, f"proxy contract unavailable: {exc}", "contract")
            return
        mode = cfg.mode if contract is not None else "monitor"
        guard = SafetyGuard(contract, mode, executed_steps=cfg.exec_steps)
        try:
            upstream, upstream_meta = await self.connect_upstream(
                {"Authorization": header} if header else None, path=websocket.url.path
            )
        except UpstreamError as exc:
            log.error("refusing robot connection: %s", exc)
            await self._deny(websocket, 503, f"upstream policy server unavailable: {exc}", "upstream")
            return

        client = websocket.client
        session = Session(
            id=new_session_id(),
            peer=f"{client.host}:{client.port}" if client else "unknown",
            path=websocket.url.path,
            upstream_url=self.upstream_url(websocket.url.path),
            mode=mode,
            exec_steps=cfg.exec_steps,
            contract_name=contract_name,
            contract_version=contract_version,
            guard=guard,
            upstream=upstream,
            upstream_metadata=upstream_meta,
        )
        self.registry.add(session)
        safety_meta: dict[str, Any] = {
            "session_id": session.id,
            "contract": contract_name,
            "contract_version": contract_version,
            "mode": mode,
            "proxy_version": __version__,
            "exec_steps": cfg.exec_steps,
            "upstream_timeout_s": cfg.upstream_timeout,
            "monitor_only": contract is None,
        }
        if contract is None:
            safety_meta["warning"] = MONITOR_ONLY_WARNING
            log.warning("session %s: %s", session.id, MONITOR_ONLY_WARNING)
        self.bus.publish(
            "session_start",
            session.id,
            {
                "contract": contract_name,
                "contract_version": contract_version,
                "mode": mode,
                "exec_steps": cfg.exec_steps,
                "upstream": session.upstream_url,
                "peer": session.peer,
                "path": session.path,
                "monitor_only": contract is None,
                "upstream_metadata": upstream_meta,
                # For the dashboard's bound series (dashboard/sink.py reads this key).
                "contract_bounds": None
                if contract is None
                else {
                    "lower": contract.lower.tolist(),
                    "upper": contract.upper.tolist(),
                    "joint_names": list(contract.joint_names) if contract.joint_names else None,
                },
            },
        )
        reason = "robot disconnected"
        try:
            await websocket.accept()
            await websocket.send_bytes(wire.packb({**upstream_meta, "safety": safety_meta}))
            reason = await self._serve(websocket, session)
        except (WebSocketDisconnect, OSError) as exc:
            reason = f"robot disconnected ({type(exc).__name__})"
        except Exception:
            # A bug, or starlette's RuntimeError for a peer that vanished mid-send: answer the
            # openpi way if the socket still works, keep the traceback in our log only.
            log.exception("session %s: relay failed", session.id)
            reason = "internal proxy error"
            await self._error_close(websocket, session, "internal proxy error")
        finally:
            await self._end(session, reason)

    async def _serve(self, websocket: WebSocket, session: Session) -> str:
        """The request loop; returns why it ended."""
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return "robot disconnected"
            t0 = self.clock()
            data = message.get("bytes")
            if data is None:
                self.metrics.malformed_frames.labels(side="robot").inc()
                await self._error_close(websocket, session, "invalid observation: expected a binary msgpack frame, got text")
                return "malformed robot frame"
            try:
                obs = wire.unpackb(data, limits=self.limits)
            except wire.DecodeError as exc:
                self.metrics.malformed_frames.labels(side="robot").inc()
                await self._error_close(websocket, session, f"invalid observation: {exc.reason}")
                return "malformed robot frame"
            if not isinstance(obs, dict):
                self.metrics.malformed_frames.labels(side="robot").inc()
                await self._error_close(websocket, session, "invalid observation: expected a msgpack map")
                return "malformed robot frame"
            try:
                async with session.lock:
                    payload, event = await self._answer(session, data, obs, t0)
            except _CannotHold as exc:
                await self._error_close(websocket, session, str(exc))
                return "no safe hold available"
            await websocket.send_bytes(payload)
            self._observe(session, event)
            self._publish_chunk(session, event)

    async def _answer(self, session: Session, data: bytes, obs: dict[str, Any], t0: float) -> tuple[bytes, dict[str, Any]]:
        """Build the response for one observation (under the session lock)."""
        if obs.get("reset") is True and session.episode_chunks > 0:
            session.new_episode()  # an in-band episode start (DESIGN.md); the fault latch is NOT cleared
        if session.fault is not None:
            return self._hold_response(session, t0, session.fault, source="latched")

        upstream = session.upstream
        t_send = self.clock()
        try:
            if upstream is None:
                raise websockets.exceptions.ConnectionClosedError(None, None)
            async with asyncio.timeout(self.config.upstream_timeout):
                await upstream.send(data)
                answer = await upstream.recv()
        except TimeoutError:
            return self._fault(session, t0, "timeout", f"upstream did not answer within {self.config.upstream_timeout:g} s")
        except websockets.exceptions.ConnectionClosed as exc:
            code = exc.rcvd.code if exc.rcvd is not None else None
            return self._fault(session, t0, "disconnected", f"upstream connection closed (code {code})")
        except OSError as exc:
            return self._fault(session, t0, "disconnected", f"upstream connection failed ({type(exc).__name__})")
        t_recv = self.clock()

        if isinstance(answer, str):
            log.error("session %s: upstream error frame: %.500s", session.id, answer)
            return self._fault(session, t0, "upstream_error", "upstream answered with an error")
        try:
            response = wire.unpackb(answer, limits=self.limits)
        except wire.DecodeError as exc:
            self.metrics.malformed_frames.labels(side="upstream").inc()
            return self._fault(session, t0, "invalid_response", f"upstream response is invalid: {exc.reason}")
        problem = _check_response(response)
        if problem is not None:
            self.metrics.malformed_frames.labels(side="upstream").inc()
            return self._fault(session, t0, "invalid_response", f"upstream response is invalid: {problem}")

        raw: np.ndarray = response["actions"]
        t_guard = self.clock()
        try:
            # Enforcement only: monitors and change detection run after the response is sent
            # (_observe), so they never add to the robot's latency.
            enforced, report = session.guard.enforce_chunk(raw)
        except Exception:
            log.exception("session %s: SafetyGuard.enforce_chunk failed", session.id)
            return self._fault(session, t0, "guard_error", "the safety guard failed on this chunk")
        t_guarded = self.clock()
        if raw.dtype.kind == "f" and enforced.dtype != raw.dtype:
            enforced = enforced.astype(raw.dtype)
        session.last_horizon = int(enforced.shape[0])
        session.last_dtype = raw.dtype
        report_dict = report.to_dict()
        timing = {
            "upstream_ms": (t_recv - t_send) * 1e3,
            "guard_ms": (t_guarded - t_guard) * 1e3,
            "total_ms": 0.0,
        }
        out = dict(response)
        out["actions"] = enforced
        # raw_actions shares the chunk's leading dimension, so ActionChunkBroker slices it per step.
        out["safety"] = {**report_dict, "session_id": session.id, "raw_actions": raw} if raw.shape[:1] == enforced.shape[:1] else {**report_dict, "session_id": session.id}
        out["proxy_timing"] = timing
        timing["total_ms"] = (self.clock() - t0) * 1e3
        payload = wire.packb(out)
        self._account(session, report_dict, report.violations, held_source="guard" if report.held else None)
        event = {
            "chunk": report.chunk,
            "raw": raw,
            "enforced": enforced,
            "report": report_dict,
            "proxy_timing": timing,
            "fault": None,
            "mode": session.mode,
            "violations": report.violations,
            "alarm": False,  # decided by _observe
            "hold_source": "guard" if report.held else None,
            "guard_report": report,
        }
        return payload, event

    def _observe(self, session: Session, event: dict[str, Any]) -> None:
        """Monitors, p-values and the detector for the chunk just answered (after the send).

        The event (audit, metrics, dashboard) carries the complete report; the robot's response
        carried the enforcement and the monitors as observed through the previous chunk, and
        learns about an alarm in the response after the chunk that raised it.
        """
        report = event.pop("guard_report", None)
        if report is None:
            return
        t0 = self.clock()
        try:
            session.guard.observe(report)
        except Exception:  # monitoring must never take the relay down
            log.exception("session %s: SafetyGuard.observe failed", session.id)
            return
        report_dict = report.to_dict()
        event["report"] = report_dict
        event["proxy_timing"] = {**event["proxy_timing"], "observe_ms": (self.clock() - t0) * 1e3}
        event["alarm"] = report.alarm
        session.last_report = report_dict
        if report.alarm:
            session.alarms += 1

    # ------------------------------------------------------------------ faults and holds

    def _fault(self, session: Session, t0: float, kind: str, message: str) -> tuple[bytes, dict[str, Any]]:
        """Trip the watchdog: latch, drop the upstream, raise fault + alarm, answer with a hold."""
        chunk = session.guard.next_chunk  # the hold below is that chunk (the guard's per-episode index)
        fault = {
            "kind": kind,
            "message": message,
            "latched": True,
            "chunk": chunk,
            "session_chunks": session.chunks,
            "time": time.time(),
            "upstream": session.upstream_url,
        }
        session.fault = fault
        session.faults += 1
        self._drop(session.upstream)
        session.upstream = None
        log.error("session %s: upstream fault (%s): %s; holding until POST /v1/sessions/%s/reset", session.id, kind, message, session.id)
        self.bus.publish("fault", session.id, {"chunk": chunk, "kind": kind, "message": message, "upstream": session.upstream_url})
        self.bus.publish(
            "alarm", session.id, {"chunk": chunk, "source": "fault", "detector": None, "message": f"{kind}: {message}"}
        )
        session.alarms += 1
        return self._hold_response(session, t0, fault, source="fault")

    def _hold_response(self, session: Session, t0: float, fault: dict[str, Any], *, source: str) -> tuple[bytes, dict[str, Any]]:
        horizon = session.last_horizon or _metadata_horizon(session.upstream_metadata) or self.config.hold_horizon
        reason = f"fault:{fault['kind']}" if source == "fault" else f"latched:{fault['kind']}"
        t_guard = self.clock()
        try:
            chunk, report = session.guard.hold(horizon, reason, fault=fault)
        except ValueError as exc:
            raise _CannotHold(
                "upstream fault and no safe hold is possible (monitor-only proxy before any chunk): "
                f"{fault['kind']}"
            ) from exc
        t_guarded = self.clock()
        chunk = chunk.astype(session.hold_dtype(), copy=False)
        report_dict = report.to_dict()
        timing = {"upstream_ms": 0.0, "guard_ms": (t_guarded - t_guard) * 1e3, "total_ms": 0.0}
        out = {"actions": chunk, "safety": {**report_dict, "session_id": session.id}, "proxy_timing": timing}
        timing["total_ms"] = (self.clock() - t0) * 1e3
        payload = wire.packb(out)
        self._account(session, report_dict, [], held_source=source)
        event = {
            "chunk": report.chunk,
            "raw": None,
            "enforced": chunk,
            "report": report_dict,
            "proxy_timing": timing,
            "fault": fault,
            "mode": session.mode,
            "violations": [],
            "alarm": False,
            "hold_source": source,
        }
        return payload, event

    def _account(self, session: Session, report_dict: dict[str, Any], violations: list[Any], *, held_source: str | None) -> None:
        session.chunks += 1
        session.episode_chunks += 1
        session.last_report = report_dict
        if held_source is not None:
            session.holds += 1
        if violations:
            session.violations.update(report_dict["violation_counts"])

    def _publish_chunk(self, session: Session, event: dict[str, Any]) -> None:
        """Events after the response went out: the robot never waits for them."""
        violations = event.pop("violations")
        alarm = event.pop("alarm")
        hold_source = event.pop("hold_source")
        report = event["report"]
        sid = session.id
        self.bus.publish("chunk", sid, event)
        if violations:
            self.bus.publish(
                "violation",
                sid,
                {
                    "chunk": report["chunk"],
                    "step_start": report["step_start"],
                    "counts": report["violation_counts"],
                    "total": len(violations),
                    "violations": [v.to_dict() for v in violations[:_EVENT_VIOLATION_LIMIT]],
                    "truncated": len(violations) > _EVENT_VIOLATION_LIMIT,
                },
            )
        if hold_source is not None:
            self.bus.publish("hold", sid, {"chunk": report["chunk"], "reason": report["hold_reason"], "source": hold_source})
        if alarm:
            self.bus.publish(
                "alarm",
                sid,
                {"chunk": report["chunk"], "source": "detector", "detector": report["detector"], "message": "change detector alarm"},
            )

    async def _error_close(self, websocket: WebSocket, session: Session, message: str) -> None:
        """openpi's error path: one short text frame, then close 1011. Never a traceback."""
        log.warning("session %s: closing with error: %s", session.id, message)
        try:
            await websocket.send_text(message)
            await websocket.close(code=1011, reason="error; see the previous text frame")
        except (WebSocketDisconnect, OSError, RuntimeError):
            pass

    async def _end(self, session: Session, reason: str) -> None:
        self._drop(session.upstream)
        session.upstream = None
        self.registry.close(session, reason)
        self.bus.publish(
            "session_end",
            session.id,
            {
                "reason": reason,
                "chunks": session.chunks,
                "holds": session.holds,
                "violations": sum(session.violations.values()),
                "alarms": session.alarms,
                "faulted": session.fault is not None,
                "duration_s": (session.ended_at or time.time()) - session.started_at,
                "summary": session.guard.summary(),
            },
        )

    # ------------------------------------------------------------------ REST actions

    async def reset(self, session: Session) -> dict[str, Any]:
        """Clear a latched fault (reconnecting the upstream if needed) and start a new episode.

        Raises UpstreamError if the upstream is still unreachable (the fault stays latched).
        """
        async with session.lock:
            if session.state != "active":
                raise LookupError("the session has ended; the robot must reconnect")
            reconnected = False
            if session.upstream is None or session.upstream.state is not State.OPEN:
                conn, meta = await self.connect_upstream(path=session.path)
                session.upstream, session.upstream_metadata = conn, meta
                reconnected = True
            cleared = session.fault
            session.fault = None
            session.new_episode()
            payload = {"cleared_fault": cleared, "reconnected": reconnected, "episode": session.episode}
            self.bus.publish("reset", session.id, payload)
            log.info("session %s: reset (cleared fault: %s, reconnected: %s)", session.id, cleared is not None, reconnected)
            return payload

    async def aclose(self) -> None:
        """Wait (briefly) for background upstream closes."""
        if self._background:
            await asyncio.wait(list(self._background), timeout=2.0)


class _CannotHold(Exception):
    pass


def _check_response(response: Any) -> str | None:
    """Why an upstream answer is unusable, or None. Shape vs contract is the guard's job (it holds)."""
    if not isinstance(response, dict):
        return "not a msgpack map"
    if "actions" not in response:
        return "no 'actions' key"
    actions = response["actions"]
    if not isinstance(actions, np.ndarray):
        return "'actions' is not an ndarray"
    if actions.dtype.kind not in "biuf":
        return f"'actions' has non-numeric dtype {actions.dtype.str}"
    if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] < 1:
        return f"'actions' must be a non-empty (H, D) array, got shape {list(actions.shape)}"
    return None


def _metadata_horizon(metadata: dict[str, Any]) -> int | None:
    h = metadata.get("action_horizon")
    return h if isinstance(h, int) and not isinstance(h, bool) and h >= 1 else None
