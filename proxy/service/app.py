"""The proxy service as a FastAPI app: the REST routers (``routes/``) plus the robots' front doors.

``create_app(config)`` builds one independent instance (a ``ProxyService``, components.py), so
several can run in one process (tests). Every enabled front door (``service.doors``, built from
``config.doors`` through the ``transports.DOORS`` table) is served the way it declares: its
``routes()`` are mounted here, its ``ws_protocol`` becomes uvicorn's ``ws=`` hook
(``app.state.robot_ws_protocol``, see server.py; openpi's door: robots upgrade on any path), and its
``start()`` / ``stop()`` run in the lifespan, after the service starts and before it stops. The REST
endpoint table is in ``routes/__init__.py``.
"""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from safecontract._version import __version__
from safecontract.proxy.service.components import ProxyService
from safecontract.proxy.service.config import ProxyConfig, is_loopback
from safecontract.proxy.service.contract_source import ContractSource
from safecontract.proxy.service.routes import ROUTERS
from safecontract.proxy.service.transports import FrontDoor

log = logging.getLogger("safecontract.proxy")

Plugin = Callable[[ProxyService], Callable[[], None] | None]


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
        log.warning("listening on %s (not loopback): the robot and REST APIs are reachable from the network",
                    config.host)
        if not config.robot_token_required:
            log.warning("--insecure-no-robot-token: robots that send no token are served from the network")


def create_app(config: ProxyConfig, *, plugins: Sequence[Plugin] = ()) -> FastAPI:
    """A new, independent proxy app for ``config``.

    plugins: called with the ProxyService at startup (e.g. the Rerun sink subscribing to
    ``service.bus``); a plugin may return a callable that is called at shutdown.
    """
    service = ProxyService(config)
    _warn_about_config(config, service.contracts)
    ws_doors = [door for door in service.doors if door.ws_protocol is not None]
    if len(ws_doors) > 1:
        raise ValueError("more than one front door wants uvicorn's WebSocket hook: "
                         + ", ".join(type(door).__name__ for door in ws_doors))

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service.start()
        started = []
        try:
            for door in service.doors:
                await door.start()
                started.append(door)
        except BaseException:  # a door that cannot start: stop those that did, then the service
            await _stop_doors(started)
            await service.gateway.aclose()
            await run_in_threadpool(service.stop)
            raise
        stops = [stop for stop in (plugin(service) for plugin in plugins) if stop is not None]
        # Everything allocated so far (modules, the app, plugins) lives as long as the process: take it
        # out of the collector's generations, so that a full collection (triggered by a frame that
        # allocates thousands of containers) scans only what was allocated since, a few ms at most,
        # instead of the whole heap (measured: 300 ms on this app).
        gc.freeze()
        try:
            yield
        finally:
            await _stop_doors(started)  # no new robots; a door's sessions end; its own connector closes
            await service.gateway.aclose()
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
    for router in ROUTERS:
        app.include_router(router)

    for door in service.doors:
        app.router.routes.extend(door.routes())
    # Every WebSocket upgrade, on any path, goes to the door that took the hook, on its own protocol
    # (server.py passes this as uvicorn's ``ws=``; None: uvicorn serves no WebSocket).
    app.state.robot_ws_protocol = ws_doors[0].ws_protocol if ws_doors else None

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        # Never leak a traceback to the caller; it goes to the log.
        log.error("internal error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse(status_code=500, content={"detail": "internal error (see the proxy log)"})

    return app


async def _stop_doors(doors: Sequence[FrontDoor]) -> None:
    for door in reversed(doors):
        try:
            await door.stop()
        except Exception:  # one door's failure must not keep the others' sessions open
            log.exception("front door %s: shutdown failed", type(door).__name__)


__all__ = ["Plugin", "ProxyService", "create_app"]
