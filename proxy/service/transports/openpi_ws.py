"""The openpi WebSocket transport: robots connect exactly as to openpi's ``WebsocketPolicyServer``.

The robot side runs on the ``websockets`` asyncio implementation, the library openpi itself serves
with, on the same port as the REST API: uvicorn parses the HTTP request and, at a WebSocket upgrade,
hands the socket to ``OpenpiWebsocketDoor.uvicorn_protocol`` (the door's ``ws_protocol``, uvicorn's
``ws=`` protocol class, see server.py), which returns a websockets ``ServerConnection``. From there on the
handshake, framing (C-accelerated masking), pings and the close handshake are websockets' own: no
ASGI message dicts, no Starlette per message.

Per robot connection:

1. ``SessionGateway.open`` with the upgrade's ``Authorization`` header and path, inside the
   handshake (``_process_request``). A refusal is an HTTP denial response on the upgrade (401 /
   503, a short plain-text body). An upstream that is not up yet: the gateway calls ``accept``,
   the handshake completes, and the robot waits for its metadata frame (openpi's client blocks in
   ``recv()``) while the gateway retries, up to ``upstream_wait`` s; then openpi's error.
2. Send ``session.hello()`` as the metadata frame.
3. Strict one-in/one-out. Each robot frame is validated by ``wire.scan_steps`` (the bounded
   decoder's rules, without building the observation: bin payloads are skipped by their length) in
   steps that yield to the event loop, so one robot's frame, however large or hostile, holds up the
   other robots for a few ms at most; a text frame or malformed one gets openpi's error shape, one
   short text frame then close 1011 (only that connection). The valid frame's bytes are forwarded
   verbatim via ``session.answer`` (a ``RobotBody`` of codec ``msgpack-numpy``) with the few
   top-level values the session reads (``reset``, the contract's ``state_key``); its ``Answer.response``
   is msgpack-encoded once and sent, then ``session.after_send`` runs monitoring and events. An
   upstream error is relayed as openpi's error shape on the robot's next request
   (``UpstreamErrorRelayed``, a ``NoSafeHold``).

Frames up to twice ``max_frame_bytes`` are received, so one over the limit gets openpi's error
shape from the validator ("frame too large"); one over twice the limit is closed 1009 by websockets
from its header (it is never buffered). Shutdown: uvicorn calls ``shutdown()`` on every connection
it tracks; ours register in uvicorn's ``server_state.connections`` and close with 1012.
"""

from __future__ import annotations

import asyncio
import logging
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from websockets.asyncio.server import Server, ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.protocol import State

from safecontract.proxy.service import cooperative
from safecontract.proxy.service.gateway import SessionGateway, SessionRefused
from safecontract.proxy.service.robot_body import MSGPACK_NUMPY, RobotBody
from safecontract.proxy.service.robot_session import GuardedSession, NoSafeHold
from safecontract.proxy.service.transports.door import FrontDoor
from safecontract.proxy.service.ws_large_frames import LargeFrameServerProtocol, NoCopyAssembler
from safecontract.wire import msgpack_numpy as wire

log = logging.getLogger("safecontract.proxy")


@dataclass(frozen=True)
class OpenpiWsConfig:
    """The openpi WebSocket door: robots upgrade on any path of the app's port and are relayed to the
    service's upstream (``ProxyConfig.upstream``); frames are bounded by ``ProxyConfig.max_frame_bytes``."""


class OpenpiWebsocketDoor(FrontDoor):
    """Served by uvicorn's ``ws=`` hook; one websockets connection (and ``_handle`` task) per robot."""

    section = OpenpiWsConfig

    def __init__(self, section: OpenpiWsConfig, gateway: SessionGateway, *,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        super().__init__(section, gateway)
        self.limits = gateway.config.wire_limits()
        self.clock = clock
        self.ws_protocol = self.uvicorn_protocol
        self._server: _EmbeddedServer | None = None  # created in the serving loop, at the first upgrade

    # ------------------------------------------------------------------ uvicorn integration

    def uvicorn_protocol(self, *, config: Any, server_state: Any, app_state: Any = None) -> asyncio.Protocol:
        """uvicorn's ``ws_protocol_class`` call at an upgrade: a websockets connection for this robot.

        config: the ``uvicorn.Config`` (``ws_max_size``, ``ws_ping_interval``, ``ws_ping_timeout``).
        server_state: uvicorn's ``ServerState`` (the connection registers there for shutdown).
        """
        if self._server is None:
            self._server = _EmbeddedServer(self._handle)
        protocol = LargeFrameServerProtocol(max_size=config.ws_max_size, logger=_WS_LOG)
        return _RobotConnection(protocol, self._server, server_state=server_state,
                                ping_interval=config.ws_ping_interval, ping_timeout=config.ws_ping_timeout,
                                close_timeout=2.0)

    async def stop(self) -> None:
        """Refuse new upgrades (503) from now on; uvicorn's shutdown closes the open ones (1012)."""
        if self._server is not None:
            self._server.closing = True
        await super().stop()

    # ------------------------------------------------------------------ one robot

    async def _process_request(self, connection: _RobotConnection, request: Request) -> Response | None:
        """The handshake's decision: None accepts (a session is open, or the robot waits for its
        upstream); a Response denies. The opening task is left on ``connection.opening``."""
        accepted = asyncio.Event()

        async def accept() -> None:
            accepted.set()  # the handshake completes when _process_request returns None

        remote = connection.remote_address
        peer = f"{remote[0]}:{remote[1]}" if remote else "unknown"
        path = urllib.parse.unquote(request.path.partition("?")[0])  # decoded, as Starlette gave it
        opening = asyncio.ensure_future(self.open_session(
            authorization=request.headers.get("Authorization"), path=path, peer=peer, surface="ws", accept=accept))
        connection.opening = opening
        waiter = asyncio.ensure_future(accepted.wait())
        try:
            await asyncio.wait({opening, waiter}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if not opening.done():
            return None  # waiting for the upstream: accept, the robot blocks for its metadata frame
        if opening.cancelled():  # the server is shutting down
            return connection.respond(503, "server shutting down\n")
        exc = opening.exception()
        if isinstance(exc, SessionRefused) and not exc.accepted:
            return connection.respond(exc.status, exc.message + "\n")
        if exc is not None and not isinstance(exc, SessionRefused):
            log.error("robot %s: opening the session failed", peer, exc_info=exc)
            return connection.respond(500, "internal proxy error\n")
        return None

    async def _handle(self, connection: _RobotConnection) -> None:
        """websockets' connection handler: handshake, then serve the session until it ends."""
        try:
            await connection.handshake(self._process_request, None, None)
            opening = connection.opening
            if connection.protocol.state is not State.OPEN:
                await _abandon(opening)
                connection.transport.abort()
                return
            server = self._server
            assert server is not None
            server.all_connections.add(connection)
            connection.start_keepalive()
            try:
                async with connection:  # closes the connection (1000) when the block ends
                    session = await _opened(connection, opening)
                    if session is not None:
                        await self._run_session(connection, session)
            finally:
                server.all_connections.discard(connection)
        except Exception:  # a bug: never let it out of the task (websockets would only log it)
            log.exception("robot connection failed")
            connection.transport.abort()
        finally:
            self._server.handler_tasks.discard(asyncio.current_task())  # type: ignore[union-attr, arg-type]

    async def _run_session(self, connection: ServerConnection, session: GuardedSession) -> None:
        reason = "robot disconnected"
        try:
            await connection.send(wire.packb(session.hello()))
            reason = await self._serve(connection, session)
        except (ConnectionClosed, OSError) as exc:
            reason = f"robot disconnected ({type(exc).__name__})"
        except Exception:
            # A bug: answer the openpi way if the socket still works, keep the traceback in our log only.
            log.exception("session %s: relay failed", session.id)
            reason = "internal proxy error"
            await _error_close(connection, session, "internal proxy error")
        finally:
            await session.close(reason)

    async def _serve(self, connection: ServerConnection, session: GuardedSession) -> str:
        """The request loop; returns why it ended."""
        wanted = session.wanted_keys
        while True:
            try:
                data = await connection.recv()
            except ConnectionClosed:
                return "robot disconnected"
            t0 = self.clock()
            obs, problem = await self._validate(data, wanted)
            if obs is None:
                session.robot_frame_rejected(problem)
                await _error_close(connection, session, problem, logged=True)
                return "malformed robot frame"
            try:
                answer = await session.answer(obs, RobotBody(MSGPACK_NUMPY, data), received_at=t0)  # type: ignore[arg-type]
            except NoSafeHold as exc:
                await _error_close(connection, session, str(exc))
                return "no safe hold available"
            await connection.send(wire.packb(answer.response))
            session.after_send(answer, received_at=t0)

    async def _validate(self, data: bytes | str, wanted: tuple[str, ...]) -> tuple[dict[str, Any] | None, str]:
        """(the top-level values in ``wanted`` that the frame has, "") for a valid frame, else
        (None, the error text for the robot)."""
        if isinstance(data, str):
            return None, "invalid observation: expected a binary msgpack frame, got text"
        try:
            obs = await cooperative.scan(data, self.limits, wanted)
        except wire.DecodeError as exc:
            return None, f"invalid observation: {exc.reason}"
        if obs is None:
            return None, "invalid observation: expected a msgpack map"
        return obs, ""


_WS_LOG = logging.getLogger("safecontract.proxy.websockets")


class _EmbeddedServer(Server):
    """A websockets ``Server`` that listens on nothing: uvicorn hands it the upgraded connections.

    It keeps websockets' bookkeeping (``handler_tasks``) and answers ``is_serving`` for the
    handshake (False after shutdown began: late upgrades get 503)."""

    def __init__(self, handler: Callable[[Any], Any]) -> None:
        super().__init__(_never_listens, handler, logger=_WS_LOG)
        self.closing = False

    def is_serving(self) -> bool:
        return not self.closing


async def _never_listens() -> asyncio.Server:  # pragma: no cover  (Server.__await__ is never used)
    raise RuntimeError("the robot WebSocket server is embedded in uvicorn and opens no socket")


class _RobotConnection(ServerConnection):
    """A websockets server connection that uvicorn's shutdown can reach (``shutdown()``)."""

    def __init__(self, protocol: LargeFrameServerProtocol, server: Server, *, server_state: Any, **kwargs: Any) -> None:
        super().__init__(protocol, server, **kwargs)
        self._server_state = server_state
        self.opening: asyncio.Future[GuardedSession] | None = None
        self._closing: asyncio.Future[None] | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)  # starts the handler task
        # A large frame's payload without websockets' final copy (nothing has been received yet).
        self.recv_messages = NoCopyAssembler(self.max_queue_high, self.max_queue_low,
                                             pause=transport.pause_reading,  # type: ignore[attr-defined]
                                             resume=transport.resume_reading)  # type: ignore[attr-defined]
        self._server_state.connections.add(self)

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        self._server_state.connections.discard(self)

    def shutdown(self) -> None:
        """uvicorn's graceful shutdown: close with 1012 (service restart), as uvicorn's own WebSocket
        protocols do; a robot still waiting for its upstream is closed too."""
        if self.opening is not None and not self.opening.done():
            self.opening.cancel()
        if self.protocol.state is State.CONNECTING:
            self.transport.abort()
            return
        self._closing = asyncio.ensure_future(self.close(1012, "server shutting down"))  # kept: not collected


async def _opened(connection: ServerConnection,
                  opening: asyncio.Future[GuardedSession] | None) -> GuardedSession | None:
    """The session once the gateway opened it; None (the robot was answered) when it was refused or
    the robot left while it waited for its upstream."""
    if opening is None:
        return None
    if not opening.done():
        closed = asyncio.ensure_future(connection.wait_closed())
        try:
            await asyncio.wait({opening, closed}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            closed.cancel()
        if not opening.done():  # the robot left while it waited for its upstream
            await _abandon(opening)
            return None
    if opening.cancelled():
        return None
    exc = opening.exception()
    if isinstance(exc, SessionRefused):
        await _send_error(connection, exc.message)
        return None
    if exc is not None:
        log.error("opening a robot session failed", exc_info=exc)
        await _send_error(connection, "internal proxy error")
        return None
    return opening.result()


async def _abandon(opening: asyncio.Future[GuardedSession] | None) -> None:
    """Stop an opening whose robot is gone; a session it completed meanwhile is closed."""
    if opening is None:
        return
    if not opening.done():
        opening.cancel()
        try:
            await opening
        except BaseException:  # noqa: BLE001  (cancelled or refused: nothing was opened)
            return
    if not opening.cancelled() and opening.exception() is None:
        await opening.result().close("robot disconnected")


async def _error_close(connection: ServerConnection, session: GuardedSession, message: str, *,
                       logged: bool = False) -> None:
    """openpi's error path: one short text frame, then close 1011. Never a traceback."""
    if not logged:
        log.warning("session %s: closing with error: %.500s", session.id, message)
    await _send_error(connection, message)


async def _send_error(connection: ServerConnection, message: str) -> None:
    try:
        await connection.send(message)
        await connection.close(1011, "error; see the previous text frame")
    except (ConnectionClosed, OSError, RuntimeError):
        pass
