"""Helpers of the reliability suite (tests/test_reliability_*.py): paced bystander robots, a
scripted openpi upstream, a black-hole upstream and the adversarial frames.

Everything runs on loopback with free ports. The robots are plain ``websockets`` sync clients in
threads (no openpi-client: lighter, so the measuring process adds little jitter); the proxy under
test is usually a child process (``ProxyProcess``), so its event loop shares no GIL with them.

"Disturbance" of a robot (the issue's figure): its worst round trip while something else happens,
minus its median round trip in a quiet window of the same run.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import websockets.sync.client
from websockets.asyncio.server import ServerConnection, serve

from safecontract.wire import msgpack_numpy as wire

H, D = 10, 4


def compliant(index: int, horizon: int = H, dim: int = D) -> np.ndarray:
    """A smooth (H, D) float32 chunk inside [-0.5, 0.5] (per-step change <= 0.01)."""
    t = np.arange(index * horizon, index * horizon + horizon, dtype=np.float64)[:, None]
    return (0.5 * np.sin(0.02 * t + np.arange(dim)[None, :])).astype(np.float32)


def observation(i: int = 0) -> dict[str, Any]:
    return {"state": np.full(D, 0.01 * (i % 10), dtype=np.float32), "prompt": "hold the line"}


# --------------------------------------------------------------------------------------- frames


def empty_maps_frame(n_lists: int = 44, per_list: int = 65_535) -> bytes:
    """The issue's 2.9 MB valid msgpack frame of empty maps (44 x 65,535 maps: 2.88 M containers)."""
    return msgpack.packb({"a": [[{}] * per_list] * n_lists})


def nested_scalars_frame(levels: int = 400, per_level: int = 60_000) -> bytes:
    """Scalars spread over nested lists (~24 MB, 24 M ints): no container completes until the end,
    so counting containers while decoding alone cannot stop it; the decoder must yield."""
    inner: list = [0]
    for _ in range(levels):
        inner = [0] * per_level + [inner]
    return msgpack.packb({"a": inner})


def adversarial_frames() -> dict[str, bytes]:
    """Valid or malformed msgpack frames that are expensive to decode naively (~3-24 MB each)."""
    return {
        "2.9 MB of empty maps": empty_maps_frame(),
        "2.9 MB of empty lists": msgpack.packb({"a": [[[]] * 65_535] * 44}),
        "2.9 MB of small ints": msgpack.packb({"a": [[0] * 65_535] * 44}),
        "3 MB of short distinct strings": msgpack.packb({"a": [[str(i) for i in range(65_535)]] * 8}),
        "12 MB of maps with 1000 keys": msgpack.packb({"a": [{f"k{i}": 0 for i in range(1000)}] * 2000}),
        "24 MB of nested scalars": nested_scalars_frame(),
        "deep nesting (1000 levels)": b"\x81\xa1a" + b"\x91" * 1000 + b"\xc0",
        "truncated 2.9 MB of maps": empty_maps_frame()[:-1000],
    }


# --------------------------------------------------------------------------------------- robots


@dataclass
class PacedRobot:
    """One robot at ``hz`` on its own connection; records (send time, round trip s) per request."""

    url: str
    hz: float = 20.0
    timeout: float = 30.0
    samples: list[tuple[float, float]] = field(default_factory=list)
    errors: list[BaseException] = field(default_factory=list)
    hello: dict[str, Any] | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> PacedRobot:
        ready = threading.Event()

        def run() -> None:
            try:
                with websockets.sync.client.connect(self.url, compression=None, max_size=None,
                                                    open_timeout=10) as ws:
                    self.hello = wire.unpackb(ws.recv(timeout=10))
                    ready.set()
                    period = 1.0 / self.hz
                    next_t = time.perf_counter()
                    i = 0
                    while not self._stop.is_set():
                        delay = next_t - time.perf_counter()
                        if delay > 0:
                            self._stop.wait(delay)
                        t0 = time.perf_counter()
                        ws.send(wire.packb(observation(i)))
                        answer = ws.recv(timeout=self.timeout)
                        self.samples.append((t0, time.perf_counter() - t0))
                        if not isinstance(answer, bytes):
                            raise AssertionError(f"robot got an error: {answer!r}")
                        wire.unpackb(answer)
                        next_t = max(next_t + period, time.perf_counter())
                        i += 1
            except BaseException as exc:  # noqa: BLE001  (reported by stop())
                self.errors.append(exc)
                ready.set()

        self._thread = threading.Thread(target=run, name="paced-robot", daemon=True)
        self._thread.start()
        if not ready.wait(15):
            raise RuntimeError("paced robot did not connect")
        if self.errors:
            raise self.errors[0]
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.timeout + 5)
        if self.errors:
            raise AssertionError(f"a bystander robot failed: {self.errors[0]!r}") from self.errors[0]

    def latencies(self, t0: float, t1: float) -> list[float]:
        """Round trips (s) of the requests sent in [t0, t1] (perf_counter)."""
        return [rt for ts, rt in self.samples if t0 <= ts <= t1]


@contextmanager
def bystanders(url: str, n: int = 3, hz: float = 20.0) -> Iterator[list[PacedRobot]]:
    robots = [PacedRobot(url, hz=hz).start() for _ in range(n)]
    try:
        yield robots
    finally:
        for r in robots:
            r.stop()


def quiet_median(robots: list[PacedRobot], seconds: float = 0.6) -> float:
    """Median round trip (s) of all robots over the next ``seconds`` (nothing else going on)."""
    t0 = time.perf_counter()
    time.sleep(seconds)
    lat = [x for r in robots for x in r.latencies(t0, time.perf_counter())]
    assert lat, "bystanders sent nothing"
    return float(np.median(lat))


def disturbance(robots: list[PacedRobot], t0: float, t1: float, baseline: float) -> float:
    """Worst round trip of any robot among requests sent in [t0, t1], minus the quiet median (s).

    A request sent shortly before t0 can also be held up: the window is widened by one period.
    """
    lat = [x for r in robots for x in r.latencies(t0 - 1.0 / r.hz, t1)]
    assert lat, "bystanders sent nothing in the window"
    return max(lat) - baseline


# --------------------------------------------------------------------------------------- upstreams


class ScriptedUpstream:
    """openpi-protocol upstream whose answer to each request is ``answer(index) -> bytes | str``
    (a str is openpi's error text frame). ``delay`` seconds before each answer (asyncio sleep)."""

    def __init__(self, answer: Callable[[int], bytes | str] | None = None, *, delay: float = 0.0,
                 metadata: dict[str, Any] | None = None) -> None:
        self.answer = answer or (lambda i: wire.packb({"actions": compliant(i)}))
        self.delay = delay
        self.metadata = metadata or {"policy": "scripted", "action_horizon": H, "action_dim": D}
        self.requests = 0
        self.connections = 0
        self.port = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    async def _handler(self, ws: ServerConnection) -> None:
        self.connections += 1
        await ws.send(wire.packb(self.metadata))
        index = 0
        try:
            async for _ in ws:
                self.requests += 1
                if self.delay:
                    await asyncio.sleep(self.delay)
                await ws.send(self.answer(index))
                index += 1
        except Exception:  # noqa: BLE001  (the proxy dropped the connection)
            pass

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._handler, "127.0.0.1", self.port, compression=None, max_size=None) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def start(self) -> ScriptedUpstream:
        self._ready.clear()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="scripted-upstream",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("scripted upstream did not start")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)

    def __enter__(self) -> ScriptedUpstream:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class BlackHole:
    """A TCP listener that accepts connections and never answers (a hung policy server's port)."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self._held: list[socket.socket] = []
        self._stop = threading.Event()
        self.sock.settimeout(0.1)
        self._thread = threading.Thread(target=self._accept, name="black-hole", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, OSError):
                continue
            self._held.append(conn)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for c in self._held:
            c.close()
        self.sock.close()
