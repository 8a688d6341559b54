"""The policy-server side of a session: one upstream connection per robot session.

``UpstreamClient`` is what the session core (``robot_session.py``) needs from an upstream, whatever
its protocol: its metadata, one request/answer exchange, a parse of the answer into the openpi shape
``{"actions": (H, D) ndarray, ...}`` (a coroutine: the session awaits it inside the watchdog
deadline, so a parse must yield to the event loop at least every few ms, as
``cooperative.unpack`` does), and a non-blocking close. ``UpstreamConnector`` opens one.
``OpenpiUpstreamConnector`` / ``OpenpiUpstream`` speak openpi's WebSocket protocol.

Errors: a connector raises ``UpstreamError`` when it cannot connect (the robot is refused with 503,
no session exists); an open client raises ``UpstreamClosed`` when the connection broke during an
exchange and ``UpstreamFault`` when the answer is an error or unusable. The session turns both into
watchdog faults (``kind`` is the fault kind of the ``fault`` event).
"""

from __future__ import annotations

import asyncio
import logging
import urllib.parse
from typing import Any, Protocol

import numpy as np
import websockets
from websockets.asyncio.client import ClientConnection, connect
from websockets.protocol import State

from safecontract.proxy.service import cooperative
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.ws_large_frames import fragments
from safecontract.wire import msgpack_numpy as wire

log = logging.getLogger("safecontract.proxy")


class UpstreamError(Exception):
    """The upstream could not be reached or spoke nonsense while connecting."""


class UpstreamClosed(Exception):
    """The upstream connection closed or failed during an exchange (fault kind ``disconnected``)."""


class UpstreamFault(Exception):
    """The upstream answered, but with an error or an unusable answer.

    kind: ``upstream_error`` (the upstream reported an error) or ``invalid_response``.
    message: safe to show the robot (no upstream internals). detail: for the proxy's log only.
    """

    def __init__(self, kind: str, message: str, detail: str | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message
        self.detail = detail


class UpstreamClient(Protocol):
    """One open upstream connection, owned by one session (requests are strictly one at a time)."""

    url: str
    metadata: dict[str, Any]

    @property
    def is_open(self) -> bool: ...

    async def exchange(self, payload: bytes) -> bytes | str:
        """Send the robot's request bytes, return the raw answer. Raises UpstreamClosed, or
        UpstreamFault for an answer over the upstream frame limit."""
        ...

    async def parse(self, answer: bytes | str) -> Any:
        """The answer as the openpi response shape (a map with ``actions``). Raises UpstreamFault.

        Cancellable, and never holds the event loop for more than a few ms at a time.
        """
        ...

    def drop(self) -> None:
        """Close without waiting (a close handshake with a hung server may hang)."""
        ...


class UpstreamConnector(Protocol):
    """Opens upstream connections for new sessions (and for REST resets)."""

    def url_for(self, path: str | None) -> str: ...

    async def connect(self, *, headers: dict[str, str] | None, path: str | None) -> UpstreamClient:
        """Connect and read the upstream's metadata. Raises UpstreamError."""
        ...

    async def aclose(self) -> None:
        """Wait (briefly) for background closes."""
        ...


class OpenpiUpstream:
    """An openpi WebSocket policy server connection (msgpack-numpy frames; text frame = error)."""

    def __init__(self, conn: ClientConnection, url: str, metadata: dict[str, Any], *,
                 limits: wire.WireLimits, background: set[asyncio.Task[Any]]) -> None:
        self._conn = conn
        self.url = url
        self.metadata = metadata
        self._limits = limits
        self._background = background

    @property
    def is_open(self) -> bool:
        return self._conn.state is State.OPEN

    async def exchange(self, payload: bytes) -> bytes | str:
        try:
            await self._conn.send(fragments(payload))  # a large observation in fragments: others keep running
            return await self._conn.recv()
        except websockets.exceptions.ConnectionClosed as exc:
            if exc.rcvd is None and exc.sent is not None and exc.sent.code == 1009:  # we refused it: too big
                raise UpstreamFault("invalid_response", f"upstream answer is larger than the "
                                    f"{self._limits.max_frame_bytes}-byte limit") from exc
            code = exc.rcvd.code if exc.rcvd is not None else None
            raise UpstreamClosed(f"upstream connection closed (code {code})") from exc
        except OSError as exc:
            raise UpstreamClosed(f"upstream connection failed ({type(exc).__name__})") from exc

    async def parse(self, answer: bytes | str) -> Any:
        if isinstance(answer, str):
            raise UpstreamFault("upstream_error", "upstream answered with an error", detail=answer)
        try:
            return await cooperative.unpack(answer, self._limits)
        except wire.DecodeError as exc:
            raise UpstreamFault("invalid_response", f"upstream response is invalid: {exc.reason}") from exc

    def drop(self) -> None:
        _close_in_background(self._conn, self._background)


class OpenpiUpstreamConnector:
    """Connects to ``config.upstream`` (plus the robot's path) over openpi's WebSocket protocol.

    One connection per session, ``compression=None``; keepalive pings are **disabled**, because an
    openpi server blocked in ``infer()`` cannot pong and would be killed (the watchdog deadline
    replaces them); never via HTTP(S)_PROXY (the policy server is addressed directly).
    """

    def __init__(self, config: ProxyConfig) -> None:
        self.config = config
        self.limits = config.wire_limits(upstream=True)
        self._background: set[asyncio.Task[Any]] = set()

    def url_for(self, path: str | None) -> str:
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

    async def connect(self, *, headers: dict[str, str] | None = None, path: str | None = None) -> OpenpiUpstream:
        """Open the connection and read its metadata frame (bounded by the connect timeout)."""
        timeout = self.config.upstream_connect_timeout
        url = self.url_for(path)
        try:
            async with asyncio.timeout(timeout):
                conn = await connect(
                    url,
                    compression=None,
                    max_size=self.limits.max_frame_bytes,
                    ping_interval=None,
                    open_timeout=timeout,
                    close_timeout=1.0,
                    additional_headers=headers,
                    proxy=None,
                )
                try:
                    first = await conn.recv()
                    problem, metadata = await self._read_metadata(first)
                except BaseException:
                    _close_in_background(conn, self._background)
                    raise
        except TimeoutError as exc:
            raise UpstreamError(f"upstream {url} did not connect and send metadata within {timeout:g} s") from exc
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise UpstreamError(f"cannot connect to upstream {url}: {type(exc).__name__}") from exc
        if problem is not None:
            _close_in_background(conn, self._background)
            raise UpstreamError(problem)
        return OpenpiUpstream(conn, url, metadata, limits=self.limits, background=self._background)

    async def _read_metadata(self, first: bytes | str) -> tuple[str | None, Any]:
        """(problem or None, metadata) of the upstream's first frame."""
        if isinstance(first, str):
            return "upstream sent a text frame instead of its metadata", None
        try:
            metadata = await cooperative.unpack(first, self.limits)
        except wire.DecodeError as exc:
            return f"upstream metadata frame is invalid: {exc.reason}", None
        if not isinstance(metadata, dict):
            return "upstream metadata frame is not a map", None
        return None, metadata

    async def aclose(self) -> None:
        if self._background:
            await asyncio.wait(list(self._background), timeout=2.0)


def check_response(response: Any) -> str | None:
    """Why a parsed upstream answer is unusable, or None: every ``UpstreamClient.parse`` must return a map
    with ``actions`` a non-empty (H, D) numeric ndarray. Shape vs contract is the guard's job (it holds).
    """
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


async def probe_upstream(url: str, *, timeout: float) -> str | None:
    """None when the openpi server at ``url`` (ws:// or wss://) answers ``GET /healthz`` with 200,
    else a short reason (no address: it is shown to callers of ``/readyz``)."""
    parts = urllib.parse.urlsplit(url)
    secure = parts.scheme == "wss"
    port = parts.port or (443 if secure else 80)
    host = parts.hostname or "localhost"
    writer = None
    try:
        async with asyncio.timeout(timeout):
            reader, writer = await asyncio.open_connection(host, port, ssl=True if secure else None)
            writer.write(f"GET /healthz HTTP/1.1\r\nHost: {parts.netloc}\r\nConnection: close\r\n\r\n".encode())
            await writer.drain()
            status_line = await reader.readline()
    except TimeoutError:
        return "upstream did not answer /healthz in time"
    except OSError:
        return "upstream unreachable"
    finally:
        if writer is not None:
            writer.close()
    fields = status_line.split()
    if len(fields) >= 2 and fields[1] == b"200":
        return None
    return "upstream /healthz did not answer 200"


def metadata_horizon(metadata: dict[str, Any]) -> int | None:
    """The upstream metadata's ``action_horizon`` when it is a positive int (openpi's usual key)."""
    h = metadata.get("action_horizon")
    return h if isinstance(h, int) and not isinstance(h, bool) and h >= 1 else None


def _close_in_background(conn: ClientConnection, background: set[asyncio.Task[Any]]) -> None:
    async def _close() -> None:
        try:
            await conn.close()
        except Exception:  # noqa: BLE001  (already broken: nothing more to do)
            pass

    task = asyncio.get_running_loop().create_task(_close())
    background.add(task)
    task.add_done_callback(background.discard)
