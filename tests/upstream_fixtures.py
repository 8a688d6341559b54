"""A small, real upstream policy server speaking openpi's WebSocket protocol, for service tests.

It runs ``websockets.asyncio.server`` on a loopback port in a background thread and encodes with
openpi-client's own ``msgpack_numpy`` (so the proxy is tested against the reference codec, not our
``wire`` module). Like openpi it sends a metadata frame first, answers one frame per request with
``actions``, ``server_timing`` and ``policy_timing``, answers ``/healthz``, and reports errors as a
text frame (a traceback-like text) followed by close 1011.

Behaviours (``server.behavior = NAME``; takes effect at the next request):

============== =============================================================================
compliant      a smooth chunk within [-0.5, 0.5], per-step change <= 0.01 (continuous across
               requests: request i covers steps i*stride .. i*stride+H-1)
oob            compliant, plus joint 0 at ``oob_value`` (default 5.0) on every step
fast           compliant, plus joint 1 alternating +-0.4 (bounds fine, velocity not)
nan            compliant with NaN at [1, 0] and Inf at [2, 3]
slow           sleeps ``delay`` s (asyncio; the server stays responsive), then compliant
die            aborts the TCP connection on receiving the request (no close frame)
garbage        answers bytes that are not msgpack
text_error     answers an openpi-style traceback text frame, then closes 1011
no_actions     answers {"policy_timing": ...} without "actions"
bad_actions    answers "actions" as a 1-D array
============== =============================================================================
"""

from __future__ import annotations

import asyncio
import http
import threading
import time
from typing import Any

import numpy as np
from openpi_client import msgpack_numpy
from websockets.asyncio.server import ServerConnection, serve
from websockets.http11 import Request, Response

BEHAVIORS = ("compliant", "oob", "fast", "nan", "slow", "die", "garbage", "text_error", "no_actions", "bad_actions")


def compliant_chunk(start_step: int, horizon: int, dim: int, dtype: Any = np.float32) -> np.ndarray:
    """(H, D) chunk: 0.5*sin(0.02*t + j); max |delta| per step = 0.01, values in [-0.5, 0.5]."""
    t = np.arange(start_step, start_step + horizon, dtype=np.float64)[:, None]
    j = np.arange(dim, dtype=np.float64)[None, :]
    return (0.5 * np.sin(0.02 * t + j)).astype(dtype)


class UpstreamServer:
    """openpi-protocol upstream on 127.0.0.1:<free port>, in a thread. Use as a context manager."""

    def __init__(
        self,
        *,
        horizon: int = 10,
        dim: int = 4,
        dtype: Any = np.float32,
        stride: int | None = None,
        metadata: dict[str, Any] | None = None,
        behavior: str = "compliant",
        delay: float = 1.0,
        oob_value: float = 5.0,
    ) -> None:
        self.horizon = horizon
        self.dim = dim
        self.dtype = np.dtype(dtype)
        self.stride = horizon if stride is None else stride
        if metadata is None:
            metadata = {"policy": "fixture", "action_dim": dim, "action_horizon": horizon}
        self.metadata = metadata
        self.behavior = behavior
        self.delay = delay
        self.oob_value = oob_value
        self.requests: list[dict[str, Any]] = []  # decoded observations, in arrival order
        self.raw_requests: list[bytes] = []
        self.connections = 0
        self.port = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    # ------------------------------------------------------------------ protocol

    def _chunk(self, index: int) -> np.ndarray:
        return compliant_chunk(index * self.stride, self.horizon, self.dim, self.dtype)

    def _respond(self, behavior: str, index: int) -> Any:
        if behavior in ("compliant", "slow"):
            actions = self._chunk(index)
        elif behavior == "oob":
            actions = self._chunk(index)
            actions[:, 0] = self.oob_value
        elif behavior == "fast":
            actions = self._chunk(index)
            actions[:, 1] = np.where(np.arange(self.horizon) % 2 == 0, 0.4, -0.4)
        elif behavior == "nan":
            actions = self._chunk(index)
            actions[1, 0] = np.nan
            actions[2, min(3, self.dim - 1)] = np.inf
        elif behavior == "no_actions":
            return {"policy_timing": {"infer_ms": 1.0}}
        elif behavior == "bad_actions":
            return {"actions": np.zeros(self.dim, dtype=self.dtype)}
        else:
            raise AssertionError(behavior)
        return {"actions": actions, "policy_timing": {"infer_ms": 0.5}}

    async def _handler(self, ws: ServerConnection) -> None:
        self.connections += 1
        await ws.send(msgpack_numpy.packb(self.metadata))
        index = 0
        prev_total_ms: float | None = None
        try:
            async for message in ws:
                t0 = time.perf_counter()
                assert isinstance(message, bytes)
                self.raw_requests.append(message)
                self.requests.append(msgpack_numpy.unpackb(message))
                behavior = self.behavior
                if behavior == "die":
                    ws.transport.abort()
                    return
                if behavior == "garbage":
                    await ws.send(b"\xc1\xc1 this is not msgpack")
                    index += 1
                    continue
                if behavior == "text_error":
                    await ws.send(
                        'Traceback (most recent call last):\n  File "/srv/secret/policy.py"\nValueError: boom'
                    )
                    await ws.close(1011, "Internal server error. Traceback included in previous frame.")
                    return
                if behavior == "slow":
                    await asyncio.sleep(self.delay)
                response = self._respond(behavior, index)
                response["server_timing"] = {"infer_ms": (time.perf_counter() - t0) * 1e3}
                if prev_total_ms is not None:
                    response["server_timing"]["prev_total_ms"] = prev_total_ms
                await ws.send(msgpack_numpy.packb(response))
                prev_total_ms = (time.perf_counter() - t0) * 1e3
                index += 1
        except Exception:  # noqa: BLE001  (a test tore the connection down; nothing to report)
            pass

    @staticmethod
    def _health(connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> UpstreamServer:
        def run() -> None:
            asyncio.run(self._main())

        self._thread = threading.Thread(target=run, name="upstream-fixture", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("upstream fixture did not start")
        return self

    async def _main(self, port: int | None = None) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(
            self._handler,
            "127.0.0.1",
            port if port is not None else self.port,
            compression=None,
            max_size=None,
            process_request=self._health,
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def stop(self) -> None:
        """Stop listening and drop every connection (the upstream 'dies')."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
        self._ready.clear()

    def restart(self) -> None:
        """Come back on the same port after ``stop()``."""
        port = self.port

        def run() -> None:
            asyncio.run(self._main(port))

        self._thread = threading.Thread(target=run, name="upstream-fixture", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("upstream fixture did not restart")

    def __enter__(self) -> UpstreamServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
