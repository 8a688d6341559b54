"""The OpenVLA-style front door: ``POST /act`` with a json-numpy body, as OpenVLA's ``deploy.py`` serves.

A robot posts ``{"image": <json-numpy array>, "instruction": str[, "unnorm_key": str]}`` (or
deploy.py's ``{"encoded": <that, as a JSON string>}``) exactly as to deploy.py; the body is
forwarded verbatim to its section's ``upstream`` (``--openvla-upstream``; ``upstream_openvla.py``)
and the answer's action is validated and enforced by the same ``GuardedSession`` as an openpi
robot's chunk: sessions, events, audit and dashboard are the same. The robot gets what deploy.py
answers, a json-numpy array (the enforced action, (D,) like the upstream's), and the safety verdict
in headers: ``X-SafeContract-Session``, ``-Held`` (``true`` / ``false``), ``-Fault`` (a fault kind,
when one). When no safe action exists the robot gets deploy.py's own failure answer, ``"error"``.

Sessions: HTTP has no connection, so a session is one robot, keyed by its ``X-Robot-Id`` header (else
its IP address); it ends after ``idle_s`` without requests (checked on each request) or at shutdown.
The robot's body is not decoded (OpenVLA observations carry no robot state): a first-request fault has
no safe hold and answers ``"error"``. Bodies over ``--max-frame-bytes`` get 413. The body goes to the
session as a ``RobotBody`` of codec ``json-numpy`` (what the dashboard decodes its camera frame from).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from fastapi.routing import APIRoute
from starlette.background import BackgroundTask
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import BaseRoute

from safecontract.proxy.service.auth import AuthResult
from safecontract.proxy.service.gateway import SessionGateway, SessionRefused
from safecontract.proxy.service.robot_body import JSON_NUMPY, RobotBody
from safecontract.proxy.service.robot_session import GuardedSession, NoSafeHold
from safecontract.proxy.service.transports.door import FrontDoor
from safecontract.proxy.service.upstream_openvla import OpenvlaUpstreamConnector
from safecontract.wire import json_numpy

log = logging.getLogger("safecontract.proxy")


@dataclass(frozen=True)
class OpenvlaRestConfig:
    """The OpenVLA-style door (``--openvla-upstream URL`` enables it).

    upstream: http(s)://HOST:PORT of the deploy.py-style server (its ``POST /act``).
    idle_s: a robot that sent nothing for this long has left: its session ends.
    """

    upstream: str
    idle_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.upstream.startswith(("http://", "https://")):
            raise ValueError(f"--openvla-upstream must be an http:// or https:// URL, got {self.upstream!r}")
        if not self.idle_s > 0:
            raise ValueError(f"the OpenVLA door's idle_s must be > 0 s, got {self.idle_s}")


class OpenvlaRestDoor(FrontDoor):
    """Served as the ASGI route ``POST /act`` (``act``); its own upstream connector (HTTP)."""

    section = OpenvlaRestConfig

    def __init__(self, section: OpenvlaRestConfig, gateway: SessionGateway, *,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        super().__init__(section, gateway)
        self.connector = OpenvlaUpstreamConnector(gateway.config, section.upstream)
        self.max_body_bytes = gateway.config.max_frame_bytes
        self.clock = clock
        self._sessions: dict[str, tuple[GuardedSession, float]] = {}
        self._opening: dict[str, asyncio.Lock] = {}

    def routes(self) -> Sequence[BaseRoute]:
        return [APIRoute("/act", self.act, methods=["POST"], tags=["robots"],
                         summary="OpenVLA-style action request (json-numpy body), guarded")]

    async def act(self, request: Request) -> Response:
        """One robot request: relay, enforce, answer the enforced action (json-numpy)."""
        t0 = self.clock()
        if self.gateway.config.robot_token_required:  # the token before a byte of the body is read
            result = self.gateway.auth.check_robot(request.headers.get("authorization"))
            if result is not AuthResult.OK:
                self.gateway.metrics.auth_failures.labels(surface="rest_act", reason=result.value).inc()
                return JSONResponse({"detail": "unauthorized: send 'Authorization: Api-Key <token>'"},
                                    status_code=401)
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            return JSONResponse({"detail": f"body over {self.max_body_bytes} bytes"}, status_code=413)
        body = await request.body()
        if len(body) > self.max_body_bytes:
            return JSONResponse({"detail": f"body over {self.max_body_bytes} bytes"}, status_code=413)
        await self._end_idle()
        key = request.headers.get("x-robot-id") or (request.client.host if request.client else "unknown")
        try:
            session = await self._session(key, request)
        except SessionRefused as refused:
            return JSONResponse({"detail": refused.message}, status_code=refused.status)
        try:
            answer = await session.answer({}, RobotBody(JSON_NUMPY, body), received_at=t0)
        except NoSafeHold as exc:
            log.warning("session %s: no safe action: %.300s", session.id, exc)
            return JSONResponse("error", headers={"X-SafeContract-Session": session.id, "X-SafeContract-Held": "true"})
        safety = answer.response["safety"]
        actions: np.ndarray = answer.response["actions"]
        if len(actions) == 1:
            actions = actions[0]  # deploy.py answers one (D,) action (an upstream (1, D) one reads the same)
        headers = {"X-SafeContract-Session": session.id, "X-SafeContract-Held": str(bool(safety["held"])).lower()}
        if safety.get("fault"):
            headers["X-SafeContract-Fault"] = str(safety["fault"]["kind"])
        return Response(json_numpy.dumps_array(actions), media_type="application/json", headers=headers,
                        background=BackgroundTask(session.after_send, answer, received_at=t0))

    async def _session(self, key: str, request: Request) -> GuardedSession:
        entry = self._sessions.get(key)
        if entry is not None and entry[0].state.state == "active":
            self._sessions[key] = (entry[0], time.monotonic())
            return entry[0]
        lock = self._opening.setdefault(key, asyncio.Lock())
        async with lock:  # two first requests of one robot: one session
            entry = self._sessions.get(key)
            if entry is not None and entry[0].state.state == "active":
                return entry[0]
            client = request.client
            session = await self.open_session(authorization=request.headers.get("authorization"), path="/act",
                                              peer=f"{client.host}:{client.port}" if client else "unknown",
                                              surface="rest_act")
            self._sessions[key] = (session, time.monotonic())
            return session

    async def _end_idle(self) -> None:
        now = time.monotonic()
        for key, (session, last) in list(self._sessions.items()):
            if now - last > self.config.idle_s:
                del self._sessions[key]
                await session.close("robot idle")

    async def stop(self) -> None:
        """End every session, then close the HTTP client (shutdown)."""
        sessions, self._sessions = self._sessions, {}
        for session, _ in sessions.values():
            await session.close("proxy shutdown")
        await super().stop()
