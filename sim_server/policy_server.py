"""An openpi-protocol WebSocket policy server around a ChunkPolicy (protocols.md §1).

Wire behaviour, matching openpi's `WebsocketPolicyServer` where it is sound:

- WebSocket on **any path**, binary msgpack frames (`safecontract.wire.msgpack_numpy`), no compression;
- on connect the server sends one frame: the policy's metadata dict;
- then strict one-in/one-out: each observation frame gets exactly one response frame
  `{"actions": (H, D), "server_timing": {"infer_ms", "prev_total_ms" (from the 2nd request)},
  "policy_timing": {"infer_ms"}}`; `prev_total_ms` spans recv..send of the previous request;
- `GET /healthz` -> 200 `OK\\n`; other plain HTTP -> 426 (websockets' default);
- an observation may carry `"reset": True` (optionally `"seed": int`): `policy.reset(seed)` runs
  before inference on that observation; both keys are removed before the policy sees it;
- errors: one short text frame (never a traceback; the traceback goes to the log), then close
  1011. The `drop` fault (`PolicyDisconnect`) closes 1011 without a text frame, or aborts the TCP
  connection, like a crashed server.

Differences from openpi, on purpose: inference runs in a worker thread (`asyncio.to_thread`) so
keepalive pings are answered during slow inference; calls into the policy are serialised by a lock
(policies are stateful and not thread-safe), so concurrent clients of a *shared* policy are served
one chunk at a time; given a factory, every connection gets its own policy instance (episode state
never leaks between robots; its `close()`, if it has one, runs when the connection ends), and the
factories of `ProcessPolicyPool` (`process_pool.py`) keep those instances in worker processes, so the
CPU-bound policies of concurrent robots use several cores; several policies can be served by URL path
(`routes`);
incoming frames are bounded by `WireLimits.max_frame_bytes` (openpi: unbounded) and fully
validated; an optional `api_key` makes the server require `Authorization: Api-Key <key>` (openpi
sends the header but never checks it).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection
from websockets.asyncio.server import serve as ws_serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from safecontract.sim_server.policies.base import ChunkPolicy, PolicyDisconnect, PolicyInputError, as_chunk
from safecontract.sim_server.routes import PolicySource, RequestError, Route, is_true, normalise_path, parse_seed
from safecontract.wire.msgpack_numpy import DEFAULT_LIMITS, DecodeError, WireLimits, packb, unpackb

__all__ = ["PolicyServer", "PolicyServerThread", "PolicySource", "serve", "start_policy_server"]

log = logging.getLogger(__name__)

_CLOSE_REASON = "Internal server error. Details in previous frame."


class PolicyServer:
    """Serves ChunkPolicies over the openpi protocol. Use `start()` / `stop()` inside a running
    event loop, or `PolicyServerThread` / `serve()` from synchronous code.

    policy: a ChunkPolicy instance (shared by all connections; calls serialised) or a factory
        (a fresh instance per connection, so concurrent robots never share episode state).
    routes: more policies by URL path, e.g. {"/pusht-expert+noise": factory}. Without routes the
        policy answers on **any** path (openpi behaviour); with routes, `policy` answers on "/"
        only and an unknown path gets an error frame listing the served paths.
    host/port: bind address; port 0 picks a free port (read `.port` after `start()`).
    limits: decoder limits for incoming observations (also the WebSocket max_size).
    api_key: if set, the upgrade must carry `Authorization: Api-Key <api_key>` (else 401).
    metadata_extra: merged into every metadata frame (e.g. deployment info); JSON/msgpack-safe.
    """

    def __init__(self, policy: PolicySource, host: str = "127.0.0.1", port: int = 0, *,
                 routes: Mapping[str, PolicySource] | None = None,
                 limits: WireLimits = DEFAULT_LIMITS, api_key: str | None = None,
                 metadata_extra: dict | None = None) -> None:
        self.host = host
        self.requested_port = int(port)
        self.limits = limits
        self.api_key = api_key
        self._default = Route("/", policy, metadata_extra)
        self._routes: dict[str, Route] = {}
        for path, source in (routes or {}).items():
            norm = normalise_path(path)
            if norm == "/" or norm in self._routes:
                raise ValueError(f"duplicate or root route path {path!r}")
            self._routes[norm] = Route(norm, source, metadata_extra)
        self.policy = self._default.shared if self._default.shared is not None else None
        self.metadata = self._default.metadata
        self._server: Server | None = None
        self.port: int | None = None
        self.requests_served = 0

    @property
    def paths(self) -> list[str]:
        """The URL paths served ("/" first)."""
        return ["/", *self._routes]

    def _route_for(self, path: str) -> Route | None:
        if not self._routes:
            return self._default
        norm = normalise_path(path)
        return self._default if norm == "/" else self._routes.get(norm)

    # ------------------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Bind and start accepting connections (returns once listening)."""
        for route in (self._default, *self._routes.values()):
            route.lock = asyncio.Lock()  # bind the locks to the running loop
        self._server = await ws_serve(
            self._handler, self.host, self.requested_port,
            compression=None, max_size=self.limits.max_frame_bytes,
            process_request=self._process_request,
        )
        sockets = list(self._server.sockets)
        self.port = int(sockets[0].getsockname()[1])
        log.info("policy server %r listening on ws://%s:%d (paths: %s)", self.metadata.get("policy"),
                 self.host, self.port, ", ".join(self.paths))

    async def stop(self) -> None:
        """Stop listening and close open connections (code 1001)."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    async def serve_forever(self) -> None:
        if self._server is None:
            await self.start()
        assert self._server is not None
        await self._server.serve_forever()

    @property
    def url(self) -> str:
        """ws://host:port of the bound server (0.0.0.0 / :: are reported as loopback)."""
        if self.port is None:
            raise RuntimeError("server not started")
        host = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(self.host, self.host)
        if ":" in host:
            host = f"[{host}]"
        return f"ws://{host}:{self.port}"

    # ------------------------------------------------------------------------------ HTTP side

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong api key\n")
        return None

    # ------------------------------------------------------------------------------ WebSocket side

    async def _handler(self, ws: ServerConnection) -> None:
        peer = ws.remote_address
        path = ws.request.path if ws.request is not None else "/"
        route = self._route_for(path)
        if route is None:
            log.warning("connection from %s for unknown path %r", peer, path)
            await self._send_error(ws, f"no policy at path {path!r}; served paths: {', '.join(self.paths)}")
            return
        log.info("connection from %s on %s", peer, route.path)
        try:
            policy, lock = await asyncio.to_thread(route.connection_policy)
        except Exception:
            log.exception("could not create the policy for %s", peer)
            await self._send_error(ws, "internal policy error; see the policy server log")
            return
        try:
            await ws.send(route.metadata_frame)
            prev_total_ms: float | None = None
            while True:
                t_start = time.perf_counter()
                message = await ws.recv()
                response = await self._respond(route, policy, lock, message, prev_total_ms)
                await ws.send(packb(response))
                prev_total_ms = (time.perf_counter() - t_start) * 1000.0
        except ConnectionClosed:
            log.info("connection from %s closed", peer)
        except PolicyDisconnect as exc:
            log.warning("dropping connection from %s: %s", peer, exc)
            if exc.abort:
                ws.transport.abort()
            else:
                await ws.close(1011, "policy disconnected")
        except RequestError as exc:
            log.warning("bad request from %s: %s", peer, exc)
            await self._send_error(ws, str(exc))
        except Exception:
            log.exception("policy inference failed for %s", peer)
            await self._send_error(ws, "internal policy error; see the policy server log")
        finally:
            # A per-connection policy that holds resources (a worker process's instance) frees them.
            close = getattr(policy, "close", None) if route.shared is None else None
            if callable(close):
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(close)

    async def _send_error(self, ws: ServerConnection, text: str) -> None:
        with contextlib.suppress(ConnectionClosed):
            await ws.send(text)
            await ws.close(1011, _CLOSE_REASON)

    async def _respond(self, route: Route, policy: ChunkPolicy, lock: asyncio.Lock, message: str | bytes,
                       prev_total_ms: float | None) -> dict:
        if isinstance(message, str):
            raise RequestError("bad observation: expected a binary msgpack frame, got text")
        try:
            obs = unpackb(message, limits=self.limits)
        except DecodeError as exc:
            raise RequestError(f"bad observation: {exc.reason}") from exc
        if not isinstance(obs, dict) or not all(isinstance(k, str) for k in obs):
            raise RequestError("bad observation: expected a map with str keys")
        reset = is_true(obs.pop("reset", False))
        seed = parse_seed(obs.pop("seed", None))
        async with lock:
            t0 = time.perf_counter()
            actions, policy_ms = await asyncio.to_thread(self._infer, route, policy, obs, reset, seed)
            infer_ms = (time.perf_counter() - t0) * 1000.0
        self.requests_served += 1
        server_timing = {"infer_ms": infer_ms}
        if prev_total_ms is not None:
            server_timing["prev_total_ms"] = prev_total_ms
        return {"actions": actions, "server_timing": server_timing, "policy_timing": {"infer_ms": policy_ms}}

    @staticmethod
    def _infer(route: Route, policy: ChunkPolicy, obs: dict, reset: bool,
               seed: int | None) -> tuple[np.ndarray, float]:
        """Worker thread: optional reset, then inference. Returns (chunk, policy ms)."""
        if reset:
            policy.reset(seed)
        t0 = time.perf_counter()
        try:
            raw = policy.infer(obs)
        except PolicyInputError as exc:
            raise RequestError(f"bad observation: {exc}") from exc
        policy_ms = (time.perf_counter() - t0) * 1000.0
        return as_chunk(raw, route.horizon, route.dim), policy_ms


@contextlib.asynccontextmanager
async def start_policy_server(policy: ChunkPolicy, host: str = "127.0.0.1", port: int = 0, **kwargs: Any):
    """`async with start_policy_server(policy) as server:` -> a started PolicyServer (server.url)."""
    server = PolicyServer(policy, host, port, **kwargs)
    await server.start()
    try:
        yield server
    finally:
        await server.stop()


class PolicyServerThread:
    """A PolicyServer on its own event loop in a daemon thread, for tests, demos and benchmarks.

    with PolicyServerThread(policy) as srv:   # binds 127.0.0.1 on a free port
        client = WebsocketClientPolicy(srv.host, srv.port)
    """

    def __init__(self, policy: PolicySource, host: str = "127.0.0.1", port: int = 0, *,
                 start_timeout_s: float = 30.0, **kwargs: Any) -> None:
        self.server = PolicyServer(policy, host, port, **kwargs)
        self.host = host
        self._timeout = start_timeout_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stopped: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def port(self) -> int:
        if self.server.port is None:
            raise RuntimeError("server not started")
        return self.server.port

    @property
    def url(self) -> str:
        return self.server.url

    def start(self) -> PolicyServerThread:
        if self._thread is not None:
            raise RuntimeError("already started")
        self._thread = threading.Thread(target=self._run, name="policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(self._timeout):
            raise TimeoutError("policy server did not start in time")
        if self._error is not None:
            raise self._error
        return self

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        finally:
            loop.close()

    async def _main(self) -> None:
        self._stopped = asyncio.Event()
        try:
            await self.server.start()
        except BaseException as exc:  # noqa: BLE001 - surfaced to the starting thread
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        await self._stopped.wait()
        await self.server.stop()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the server and join the thread (idempotent)."""
        if self._thread is None or self._loop is None or self._stopped is None:
            return
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stopped.set)
            self._thread.join(timeout_s)
        self._thread = None

    def __enter__(self) -> PolicyServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve(policy: PolicySource, host: str = "127.0.0.1", port: int = 8000, **kwargs: Any) -> None:
    """Serve `policy` until SIGINT/SIGTERM (blocking)."""
    import signal

    async def main() -> None:
        server = PolicyServer(policy, host, port, **kwargs)
        await server.start()
        print(f"serving {server.metadata.get('policy')!r} on {server.url} (healthz: http://{server.url[5:]}/healthz)",
              flush=True)
        for path in server.paths[1:]:
            print(f"  and {path} on {server.url}{path}", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        await server.stop()

    asyncio.run(main())
