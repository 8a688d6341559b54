"""The proxy service as a FastAPI app: the WebSocket relay (any path) plus the REST API.

``create_app(config)`` builds one independent instance (its own EventBus, SQLite store, audit
writer, Prometheus registry, session registry), so several can run in one process (tests).

REST (JSON; OpenAPI at ``/docs``). GET endpoints are open; every POST/PUT/DELETE needs the token
(see ``auth.py``). Bad input is always a 4xx with ``{"detail": ...}``, never a 500.

=========================================  =====================================================
``GET /healthz``                           ``OK\\n`` (like openpi)
``GET /metrics``                           Prometheus text
``GET /v1/contracts``                      ``{"contracts": [{name, version, updated_at, source, n_versions}]}``
``GET /v1/contracts/{name}[?version=N]``   ``{name, version, created_at, source, contract}``
``GET /v1/contracts/{name}/versions``      ``{name, versions: [{version, created_at, source}]}``
``PUT /v1/contracts/{name}``               body: a contract (schema v1); stores a new version
``DELETE /v1/contracts/{name}``            hides it (history kept for the audit trail); 204
``POST /v1/contracts/{name}/calibrate``    JSON ``{"episodes": [{"actions": [[..]]}], "alpha", "seed",
                                           "envelope": {"lower", "upper"}?, "cal_fraction"?,
                                           "velocity_percentile"?, "joint_names"?}`` or the same as
                                           msgpack-numpy (``Content-Type: application/msgpack``;
                                           episodes as ndarrays); answers ``{name, version,
                                           contract, report, table}``
``POST /v1/monitors/select``               ``select_monitors(body)``; its ValueError -> 422
``GET /v1/sessions[?state=active]``        ``{"sessions": [summary]}``
``GET /v1/sessions/{id}``                  counts, latest report, fault state, outcome (or the
                                           persisted record of a session from before a restart)
``POST /v1/sessions/{id}/reset``           clear a latched fault (reconnects upstream), new episode
``POST /v1/sessions/{id}/outcome``         ``{"success": bool, "steps": int, "coverage": float|null}``;
                                           answers after the audit log committed it (``persisted``)
``GET /v1/audit``                          committed audit rows (``session_id``, ``kind``, ``after``, ``limit``)
=========================================  =====================================================
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from typing import Annotated, Any

import numpy as np
from fastapi import Body, Depends, FastAPI, HTTPException, Path, Query, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, field_validator

from safecontract._version import __version__
from safecontract.wire import msgpack_numpy as wire
from safecontract.proxy.contract import Contract
from safecontract.proxy.service.auth import NO_TOKEN_MESSAGE, AuthResult, Authenticator
from safecontract.proxy.service.config import ProxyConfig, is_loopback
from safecontract.proxy.service.events import EventBus
from safecontract.proxy.service.metrics import CONTENT_TYPE, ProxyMetrics
from safecontract.proxy.service.relay import ContractSource, Relay, UpstreamError
from safecontract.proxy.service.session import SessionRegistry
from safecontract.proxy.service.store import AuditWriter, Store, to_jsonable

log = logging.getLogger("safecontract.proxy")

NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
NameParam = Annotated[str, Path(description="contract name")]
_CALIBRATE_KEYS = {"episodes", "alpha", "seed", "envelope", "cal_fraction", "velocity_percentile", "joint_names"}


class ProxyService:
    """Everything one app instance owns."""

    def __init__(self, config: ProxyConfig) -> None:
        self.config = config
        self.bus = EventBus()
        self.store = Store(config.db_path)
        self.auth = Authenticator(config.token, config.insecure_no_token)
        self.metrics = ProxyMetrics(self.bus, queue_size=config.metrics_queue_size)
        self.writer = AuditWriter(
            self.store, self.bus, flush_interval=config.audit_flush_interval, queue_size=config.audit_queue_size
        )
        self.registry = SessionRegistry(keep=config.sessions_kept)
        self.metrics.track_active_sessions(lambda: len(self.registry.active()))
        self.contracts = ContractSource(config.contract, self.store)
        self.relay = Relay(
            config,
            bus=self.bus,
            metrics=self.metrics,
            registry=self.registry,
            contracts=self.contracts,
            auth=self.auth,
        )
        self._started = False

    def start(self) -> None:
        if not self._started:
            self.writer.start()
            self.metrics.start()
            self._started = True

    def stop(self) -> None:
        if self._started:
            self.writer.stop()
            self.metrics.stop()
            self._started = False
        self.store.close()


def _warn_about_config(config: ProxyConfig, contracts: ContractSource) -> None:
    if contracts.kind == "none":
        log.warning("!" * 80)
        log.warning("NO CONTRACT: the proxy runs MONITOR-ONLY; actions are not bounded or rate-limited.")
        log.warning("Pass --contract NAME_OR_FILE to enforce one.")
        log.warning("!" * 80)
    if config.token is None and not config.insecure_no_token:
        log.warning("no API token configured: POST/PUT/DELETE endpoints answer 403 (set --token or SAFECONTRACT_TOKEN)")
    if config.token is None and config.insecure_no_token:
        log.warning("--insecure-no-token: anyone who can reach this port may change contracts and reset sessions")
    if not is_loopback(config.host):
        log.warning("listening on %s (not loopback): the robot and REST APIs are reachable from the network", config.host)


Plugin = Callable[["ProxyService"], Callable[[], None] | None]


def create_app(config: ProxyConfig, *, plugins: Sequence[Plugin] = ()) -> FastAPI:
    """A new, independent proxy app for ``config``.

    plugins: called with the ProxyService at startup (e.g. the Rerun sink subscribing to
    ``service.bus``); a plugin may return a callable that is called at shutdown.
    """
    service = ProxyService(config)
    _warn_about_config(config, service.contracts)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service.start()
        stops = [stop for stop in (plugin(service) for plugin in plugins) if stop is not None]
        try:
            yield
        finally:
            await service.relay.aclose()
            for stop in reversed(stops):
                try:
                    stop()
                except Exception:  # a broken plugin must not keep the store from closing
                    log.exception("plugin shutdown failed")
            await run_in_threadpool(service.stop)

    app = FastAPI(
        title="SafeContract proxy",
        version=__version__,
        description=(
            "Runtime safety proxy for robot policies. Robots connect over the openpi WebSocket protocol on any "
            "path; this REST API manages contracts, calibration, monitor selection and sessions."
        ),
        lifespan=lifespan,
    )
    app.state.service = service

    # ------------------------------------------------------------------ auth

    def require_write(request: Request) -> None:
        result = service.auth.check_mutating(request.headers.get("authorization"))
        if result is AuthResult.OK:
            return
        service.metrics.auth_failures.labels(surface="rest", reason=result.value).inc()
        if result is AuthResult.NOT_CONFIGURED:
            raise HTTPException(status_code=403, detail=NO_TOKEN_MESSAGE)
        raise HTTPException(
            status_code=401,
            detail="missing or invalid token: send 'Authorization: Bearer <token>' or 'Authorization: Api-Key <token>'",
            headers={"WWW-Authenticate": 'Bearer realm="safecontract"'},
        )

    Write = Depends(require_write)

    def check_name(name: str) -> str:
        if not NAME_RE.fullmatch(name):
            raise HTTPException(
                status_code=422,
                detail="contract names are 1-128 characters of letters, digits, '.', '_' or '-', starting with a letter or digit",
            )
        return name

    # ------------------------------------------------------------------ health and metrics

    @app.get("/healthz", response_class=PlainTextResponse, tags=["health"])
    async def healthz() -> PlainTextResponse:
        return PlainTextResponse("OK\n")

    @app.get("/metrics", tags=["health"])
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type=CONTENT_TYPE)

    # ------------------------------------------------------------------ contracts

    @app.get("/v1/contracts", tags=["contracts"])
    async def list_contracts() -> dict[str, Any]:
        return {"contracts": await run_in_threadpool(service.store.list_contracts)}

    @app.get("/v1/contracts/{name}", tags=["contracts"])
    async def get_contract(name: NameParam, version: Annotated[int | None, Query(ge=1)] = None) -> dict[str, Any]:
        check_name(name)
        record = await run_in_threadpool(service.store.get_contract, name, version)
        if record is None:
            what = f"contract {name!r}" + (f" version {version}" if version is not None else "")
            raise HTTPException(status_code=404, detail=f"{what} not found")
        return record.to_dict()

    @app.get("/v1/contracts/{name}/versions", tags=["contracts"])
    async def contract_versions(name: NameParam) -> dict[str, Any]:
        check_name(name)
        versions = await run_in_threadpool(service.store.contract_versions, name)
        if versions is None:
            raise HTTPException(status_code=404, detail=f"contract {name!r} not found")
        return {"name": name, "versions": versions}

    @app.put("/v1/contracts/{name}", tags=["contracts"], dependencies=[Write])
    async def put_contract(
        name: NameParam,
        body: Annotated[dict[str, Any], Body(description="a contract, schema v1 (Contract.to_dict()); its name is the URL's")],
    ) -> dict[str, Any]:
        check_name(name)
        try:
            # The URL names the contract: a "name" in the body (e.g. copied from another contract) is replaced.
            contract = Contract.from_dict({**body, "name": name})
        except (ValueError, TypeError) as exc:
            raise HTTPException(status_code=422, detail=f"invalid contract: {exc}") from None
        stored = contract.to_dict()
        version = await run_in_threadpool(service.store.put_contract, name, stored, source="put")
        return {"name": name, "version": version, "contract": stored}

    @app.delete("/v1/contracts/{name}", tags=["contracts"], dependencies=[Write], status_code=204)
    async def delete_contract(name: NameParam) -> Response:
        check_name(name)
        if not await run_in_threadpool(service.store.delete_contract, name):
            raise HTTPException(status_code=404, detail=f"contract {name!r} not found")
        return Response(status_code=204)

    @app.post(
        "/v1/contracts/{name}/calibrate",
        tags=["contracts"],
        dependencies=[Write],
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {
                        "schema": {
                            "type": "object",
                            "required": ["episodes"],
                            "properties": {
                                "episodes": {
                                    "type": "array",
                                    "items": {"type": "object", "properties": {"actions": {"type": "array"}}},
                                },
                                "alpha": {"type": "number", "default": 0.05},
                                "seed": {"type": "integer", "default": 0},
                                "envelope": {
                                    "type": "object",
                                    "properties": {"lower": {"type": "array"}, "upper": {"type": "array"}},
                                },
                                "cal_fraction": {"type": "number"},
                                "velocity_percentile": {"type": "number"},
                                "joint_names": {"type": "array", "items": {"type": "string"}},
                            },
                        }
                    },
                    "application/msgpack": {
                        "schema": {"type": "string", "format": "binary", "description": "msgpack-numpy, episodes as (T, D) ndarrays"}
                    },
                },
            }
        },
    )
    async def calibrate_contract(name: NameParam, request: Request) -> dict[str, Any]:
        check_name(name)
        body = await _read_body(request, service.config)
        episodes, kwargs = _parse_calibration(body)
        # calibrate() plus the monitor thresholds derived from the same demos (stored in the contract).
        from safecontract.proxy.guard import calibrate_contract as calibrate

        try:
            # CPU-bound: off the event loop so the relay keeps serving robots.
            contract, report = await run_in_threadpool(lambda: calibrate(episodes, name=name, **kwargs))
        except (ValueError, TypeError) as exc:
            raise HTTPException(status_code=422, detail=f"calibration failed: {exc}") from None
        stored = contract.to_dict()
        version = await run_in_threadpool(service.store.put_contract, name, stored, source="calibrate")
        return to_jsonable(
            {"name": name, "version": version, "contract": stored, "report": report.to_dict(), "table": report.format_table()}
        )

    # ------------------------------------------------------------------ monitor selection

    @app.post("/v1/monitors/select", tags=["monitors"], dependencies=[Write])
    async def select(body: Annotated[dict[str, Any], Body(description="labelled episodes (architecture.md)")]) -> Any:
        from safecontract.proxy.select import select_monitors

        try:
            result = await run_in_threadpool(select_monitors, body)
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        except (TypeError, KeyError, IndexError) as exc:
            # select_monitors should raise ValueError for bad bodies; never let bad input become a 500.
            log.warning("select_monitors raised %s on a request body", type(exc).__name__, exc_info=True)
            raise HTTPException(status_code=422, detail=f"invalid body: {type(exc).__name__}: {exc}") from None
        return to_jsonable(result)

    # ------------------------------------------------------------------ sessions

    @app.get("/v1/sessions", tags=["sessions"])
    async def list_sessions(state: Annotated[str | None, Query(pattern="^(active|closed)$")] = None) -> dict[str, Any]:
        sessions = [s.summary() for s in service.registry.all() if state is None or s.state == state]
        return to_jsonable({"sessions": sessions})

    @app.get("/v1/sessions/{session_id}", tags=["sessions"])
    async def get_session(session_id: str) -> dict[str, Any]:
        session = service.registry.get(session_id)
        if session is not None:
            # Subscribers (audit writer, metrics, Rerun sink) that fell behind and dropped this session's events.
            return {**session.detail(), "event_drops": service.bus.drops_for_session(session_id)}
        record = await run_in_threadpool(service.store.session_record, session_id)
        if record is None:
            raise HTTPException(status_code=404, detail=f"session {session_id!r} not found")
        return to_jsonable(record)

    @app.post("/v1/sessions/{session_id}/reset", tags=["sessions"], dependencies=[Write])
    async def reset_session(session_id: str) -> dict[str, Any]:
        session = service.registry.get(session_id)
        if session is None:
            raise HTTPException(status_code=404, detail=f"session {session_id!r} not found (or not connected to this proxy)")
        try:
            result = await service.relay.reset(session)
        except LookupError as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from None
        except UpstreamError as exc:
            raise HTTPException(status_code=503, detail=f"upstream still unavailable, fault stays latched: {exc}") from None
        return to_jsonable({"session_id": session_id, **result})

    @app.post("/v1/sessions/{session_id}/outcome", tags=["sessions"], dependencies=[Write])
    async def post_outcome(session_id: str, outcome: Outcome) -> dict[str, Any]:
        session = service.registry.get(session_id)
        episode = session.episode if session is not None else 0
        if session is None and await run_in_threadpool(service.store.session_record, session_id) is None:
            raise HTTPException(status_code=404, detail=f"session {session_id!r} not found")
        record = {"success": outcome.success, "steps": outcome.steps, "coverage": outcome.coverage, "episode": episode}
        if session is not None:
            session.outcome = record
        service.bus.publish("outcome", session_id, record)
        persisted = await run_in_threadpool(service.writer.flush, 5.0)
        answer: dict[str, Any] = {"session_id": session_id, "outcome": record, "persisted": persisted}
        if session is not None:
            # The proxy's own counts (alarms included: monitoring of the last chunk has run by now).
            answer["session"] = to_jsonable(session.summary())
        return answer

    @app.get("/v1/audit", tags=["sessions"])
    async def audit(
        session_id: str | None = None,
        kind: str | None = None,
        after: Annotated[int, Query(ge=0)] = 0,
        limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    ) -> dict[str, Any]:
        rows = await run_in_threadpool(
            lambda: service.store.audit(session_id=session_id, kind=kind, after=after, limit=limit)
        )
        return {"events": rows, "next_after": rows[-1]["id"] if rows else after}

    # ------------------------------------------------------------------ the robot side (last: any path)

    @app.websocket("/{path:path}")
    async def robot(websocket: WebSocket, path: str) -> None:
        await service.relay.handle(websocket)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        # Never leak a traceback to the caller; it goes to the log.
        log.error("internal error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse(status_code=500, content={"detail": "internal error (see the proxy log)"})

    return app


class Outcome(BaseModel):
    """An episode outcome reported by the robot."""

    model_config = ConfigDict(extra="forbid")
    success: StrictBool
    steps: StrictInt = Field(ge=0)
    coverage: float | None = Field(default=None, ge=0.0, le=1.0)

    @field_validator("coverage")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("coverage must be finite")
        return v


async def _read_body(request: Request, config: ProxyConfig) -> dict[str, Any]:
    """The calibrate body as a dict, from JSON or msgpack-numpy, bounded in size."""
    ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > config.max_calibration_bytes:
        raise HTTPException(status_code=413, detail=f"body larger than {config.max_calibration_bytes} bytes")
    chunks: list[bytes] = []
    size = 0
    async for part in request.stream():
        size += len(part)
        if size > config.max_calibration_bytes:
            raise HTTPException(status_code=413, detail=f"body larger than {config.max_calibration_bytes} bytes")
        chunks.append(part)
    raw = b"".join(chunks)
    if ctype in MSGPACK_TYPES:
        limits = wire.WireLimits(
            max_frame_bytes=config.max_calibration_bytes, max_container_len=1 << 20, max_elements=1 << 28
        )
        try:
            body = wire.unpackb(raw, limits=limits)
        except wire.DecodeError as exc:
            raise HTTPException(status_code=422, detail=f"invalid msgpack body: {exc.reason}") from None
    elif ctype in ("application/json", "") or ctype.endswith("+json"):
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise HTTPException(status_code=422, detail=f"invalid JSON body: {exc}") from None
    else:
        raise HTTPException(status_code=415, detail=f"unsupported Content-Type {ctype!r}; use application/json or application/msgpack")
    if not isinstance(body, dict):
        raise HTTPException(status_code=422, detail="the body must be an object")
    return body


def _fail(msg: str) -> HTTPException:
    return HTTPException(status_code=422, detail=msg)


def _as_matrix(value: Any, where: str) -> np.ndarray:
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise _fail(f"{where}: actions must be numeric, got dtype {value.dtype.str}")
        arr = value.astype(np.float64)
    else:
        if not isinstance(value, list):
            raise _fail(f"{where}: actions must be a list of rows ([[a0, a1, ...], ...])")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (ValueError, TypeError):
            raise _fail(f"{where}: actions must be a rectangular list of numbers") from None
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 1:
        raise _fail(f"{where}: actions must be (T, D) with T >= 2 and D >= 1, got shape {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise _fail(f"{where}: actions contain NaN or Inf")
    return arr


def _number(body: dict[str, Any], key: str, default: float | None, lo: float, hi: float, *, lo_open: bool, hi_open: bool) -> float | None:
    if key not in body or body[key] is None:
        return default
    v = body[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(float(v)):
        raise _fail(f"{key} must be a finite number")
    v = float(v)
    if (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi):
        raise _fail(f"{key} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}, got {v:g}")
    return v


def _parse_calibration(body: dict[str, Any]) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Validate a calibrate body; 422 with a precise message on anything wrong."""
    unknown = sorted(set(body) - _CALIBRATE_KEYS)
    if unknown:
        raise _fail(f"unknown keys {unknown}; allowed: {sorted(_CALIBRATE_KEYS)}")
    eps = body.get("episodes")
    if not isinstance(eps, list) or not eps:
        raise _fail("episodes must be a non-empty list")
    episodes: list[np.ndarray] = []
    for i, ep in enumerate(eps):
        where = f"episodes[{i}]"
        if isinstance(ep, dict):
            # Other keys of an episode record (seed, success, steps, coverage, ...: what
            # `safecontract record-demos` writes) are ignored, as offline calibration does.
            if "actions" not in ep:
                raise _fail(f"{where} must be {{'actions': [[...], ...], ...}} (or a bare array)")
            ep = ep["actions"]
        episodes.append(_as_matrix(ep, where))
    dim = episodes[0].shape[1]
    for i, ep in enumerate(episodes):
        if ep.shape[1] != dim:
            raise _fail(f"episodes[{i}] has {ep.shape[1]} action dims, episodes[0] has {dim}")
    kwargs: dict[str, Any] = {}
    kwargs["alpha"] = _number(body, "alpha", 0.05, 0.0, 1.0, lo_open=True, hi_open=True)
    cal = _number(body, "cal_fraction", None, 0.0, 1.0, lo_open=True, hi_open=True)
    if cal is not None:
        kwargs["cal_fraction"] = cal
    vp = _number(body, "velocity_percentile", None, 0.0, 100.0, lo_open=True, hi_open=False)
    if vp is not None:
        kwargs["velocity_percentile"] = vp
    seed = body.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**63:
        raise _fail("seed must be a non-negative integer")
    kwargs["seed"] = int(seed)
    env = body.get("envelope")
    if env is not None:
        if not isinstance(env, dict) or set(env) != {"lower", "upper"}:
            raise _fail("envelope must be {'lower': [...], 'upper': [...]} with one value per action dim")
        bounds = []
        for side in ("lower", "upper"):
            try:
                b = np.asarray(env[side], dtype=np.float64)
            except (ValueError, TypeError):
                raise _fail(f"envelope.{side} must be a list of numbers") from None
            if b.shape != (dim,) or not np.isfinite(b).all():
                raise _fail(f"envelope.{side} must be {dim} finite numbers")
            bounds.append(b)
        if np.any(bounds[0] > bounds[1]):
            raise _fail("envelope.lower must be <= envelope.upper")
        kwargs["envelope"] = (bounds[0], bounds[1])
    names = body.get("joint_names")
    if names is not None:
        if not isinstance(names, list) or len(names) != dim or not all(isinstance(n, str) for n in names):
            raise _fail(f"joint_names must be a list of {dim} strings")
        kwargs["joint_names"] = tuple(names)
    return episodes, kwargs


__all__ = ["Outcome", "Plugin", "ProxyService", "create_app"]
