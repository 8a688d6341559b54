"""The proxy service as a FastAPI app: the REST routers (``routes/``) plus the robot transport.

``create_app(config)`` builds one independent instance (a ``ProxyService``, components.py), so
several can run in one process (tests). Robots connect over the openpi WebSocket protocol on any
path (``transports/openpi_ws.py``, served by uvicorn's ``ws=`` hook: ``app.state.robot_ws_protocol``,
see server.py); the endpoint table is in ``routes/__init__.py``.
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
from safecontract.proxy.service.transports.openpi_ws import OpenpiWebsocketTransport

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
    openpi = OpenpiWebsocketTransport(service.gateway, limits=config.wire_limits())
    openvla = None
    if service.openvla_gateway is not None:
        from safecontract.proxy.service.transports.openvla_rest import OpenvlaRestTransport

        openvla = OpenvlaRestTransport(service.openvla_gateway, max_body_bytes=config.max_frame_bytes)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service.start()
        stops = [stop for stop in (plugin(service) for plugin in plugins) if stop is not None]
        # Everything allocated so far (modules, the app, plugins) lives as long as the process: take it
        # out of the collector's generations, so that a full collection (triggered by a frame that
        # allocates thousands of containers) scans only what was allocated since, a few ms at most,
        # instead of the whole heap (measured: 300 ms on this app).
        gc.freeze()
        try:
            yield
        finally:
            openpi.close_connections()  # a late upgrade gets 503
            if openvla is not None:
                await openvla.aclose()
                await service.openvla_gateway.aclose()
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

    if openvla is not None:  # the OpenVLA-style front door (transports/openvla_rest.py)
        app.add_api_route("/act", openvla.act, methods=["POST"], tags=["robots"],
                          summary="OpenVLA-style action request (json-numpy body), guarded")

    # The robot side: every WebSocket upgrade, on any path, goes to the openpi transport, which
    # serves it on websockets' own protocol (server.py passes this as uvicorn's ``ws=``).
    app.state.robot_ws_protocol = openpi.uvicorn_protocol

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        # Never leak a traceback to the caller; it goes to the log.
        log.error("internal error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse(status_code=500, content={"detail": "internal error (see the proxy log)"})

    return app


__all__ = ["Plugin", "ProxyService", "create_app"]
