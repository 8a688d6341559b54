"""The openpi WebSocket transport: robots connect exactly as to openpi's ``WebsocketPolicyServer``.

Per robot connection (``OpenpiWebsocketTransport.handle``, mounted on every path):

1. ``SessionGateway.open`` with the upgrade's ``Authorization`` header and path; a refusal is an
   HTTP denial response on the upgrade (401 / 503, a short plain-text body). An upstream that is not
   up yet: the upgrade is accepted and the robot waits for its metadata frame (openpi's client
   blocks in ``recv()``) while the gateway retries, up to ``upstream_wait`` s; then openpi's error.
2. Accept (unless done), send ``session.hello()`` as the metadata frame.
3. Strict one-in/one-out. Each robot frame is validated by the bounded decoder (the same limits
   as the upstream side) in steps that yield to the event loop (``cooperative.unpack``), so one
   robot's frame, however large or hostile, holds up the other robots for a few ms at most; a
   text frame or malformed one gets openpi's error shape, one short text frame then close 1011
   (only that connection). The valid frame's bytes are forwarded verbatim
   via ``session.answer``; its ``Answer.response`` is msgpack-encoded and sent, then
   ``session.after_send`` runs monitoring and events. An upstream error is relayed as openpi's
   error shape on the robot's next request (``UpstreamErrorRelayed``, a ``NoSafeHold``).

The socket is served by uvicorn, whose protocol layer answers robot pings while the session awaits
the upstream.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from starlette.responses import PlainTextResponse
from starlette.websockets import WebSocket, WebSocketDisconnect

from safecontract.proxy.service import cooperative
from safecontract.proxy.service.gateway import SessionGateway, SessionRefused
from safecontract.proxy.service.robot_session import GuardedSession, NoSafeHold
from safecontract.wire import msgpack_numpy as wire

log = logging.getLogger("safecontract.proxy")


class OpenpiWebsocketTransport:
    """One instance per app; one ``handle`` call per robot WebSocket."""

    def __init__(self, gateway: SessionGateway, *, limits: wire.WireLimits,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.gateway = gateway
        self.limits = limits
        self.clock = clock

    async def handle(self, websocket: WebSocket) -> None:
        """Serve one robot connection until it closes."""
        client = websocket.client
        accepted = False

        async def accept() -> None:
            nonlocal accepted
            await websocket.accept()
            accepted = True

        try:
            session = await self.gateway.open(
                authorization=websocket.headers.get("authorization"),
                path=websocket.url.path,
                peer=f"{client.host}:{client.port}" if client else "unknown",
                accept=accept,
            )
        except SessionRefused as refused:
            if accepted:
                await _send_error(websocket, refused.message)
            else:
                await _deny(websocket, refused.status, refused.message)
            return
        except (WebSocketDisconnect, OSError, RuntimeError):
            return  # the robot left while it waited for the upstream
        reason = "robot disconnected"
        try:
            if not accepted:
                await websocket.accept()
            await websocket.send_bytes(wire.packb(session.hello()))
            reason = await self._serve(websocket, session)
        except (WebSocketDisconnect, OSError) as exc:
            reason = f"robot disconnected ({type(exc).__name__})"
        except Exception:
            # A bug, or starlette's RuntimeError for a peer that vanished mid-send: answer the
            # openpi way if the socket still works, keep the traceback in our log only.
            log.exception("session %s: relay failed", session.id)
            reason = "internal proxy error"
            await _error_close(websocket, session, "internal proxy error")
        finally:
            await session.close(reason)

    async def _serve(self, websocket: WebSocket, session: GuardedSession) -> str:
        """The request loop; returns why it ended."""
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return "robot disconnected"
            t0 = self.clock()
            data = message.get("bytes")
            obs, problem = await self._decode(data)
            if obs is None or data is None:
                session.robot_frame_rejected(problem)
                await _error_close(websocket, session, problem, logged=True)
                return "malformed robot frame"
            try:
                answer = await session.answer(obs, data, received_at=t0)
            except NoSafeHold as exc:
                await _error_close(websocket, session, str(exc))
                return "no safe hold available"
            await websocket.send_bytes(wire.packb(answer.response))
            session.after_send(answer, received_at=t0)

    async def _decode(self, data: bytes | None) -> tuple[dict[str, Any] | None, str]:
        """(observation, "") for a valid frame, else (None, the error text for the robot)."""
        if data is None:
            return None, "invalid observation: expected a binary msgpack frame, got text"
        try:
            obs = await cooperative.unpack(data, self.limits)
        except wire.DecodeError as exc:
            return None, f"invalid observation: {exc.reason}"
        if not isinstance(obs, dict):
            return None, "invalid observation: expected a msgpack map"
        return obs, ""


async def _deny(websocket: WebSocket, status: int, message: str) -> None:
    try:
        await websocket.send_denial_response(PlainTextResponse(message + "\n", status_code=status))
    except RuntimeError:  # an ASGI server without the denial-response extension: plain refusal
        await websocket.close(code=1008)


async def _error_close(websocket: WebSocket, session: GuardedSession, message: str, *, logged: bool = False) -> None:
    """openpi's error path: one short text frame, then close 1011. Never a traceback."""
    if not logged:
        log.warning("session %s: closing with error: %.500s", session.id, message)
    await _send_error(websocket, message)


async def _send_error(websocket: WebSocket, message: str) -> None:
    try:
        await websocket.send_text(message)
        await websocket.close(code=1011, reason="error; see the previous text frame")
    except (WebSocketDisconnect, OSError, RuntimeError):
        pass
