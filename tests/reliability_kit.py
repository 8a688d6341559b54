"""Helpers of the reliability suite (tests/test_reliability_*.py): paced bystander robots, a
scripted openpi upstream, a black-hole upstream and the adversarial frames.

Everything runs on loopback with free ports. The robots are plain ``websockets`` sync clients in
threads (no openpi-client: lighter), run by ``BystanderFleet`` in a child process of their own; the
proxy under test is a child process too (``ProxyProcess``), so neither shares a GIL with the test
process that sends the hostile inputs.

"Disturbance" of a robot (the issue's figure): its worst round trip while something else happens,
minus its median round trip in a quiet window of the same run.
"""

from __future__ import annotations

import asyncio
import http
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


def nested_scalars_frame(levels: int = 1000, per_level: int = 4000) -> bytes:
    """4 M ints spread over 1000 nested lists (each within the per-container limit): no container
    closes until the end, so counting at container close alone cannot stop it early."""
    inner: list = [0]
    for _ in range(levels):
        inner = [0] * per_level + [inner]
    return msgpack.packb({"a": inner})


def header_bomb_frame(levels: int = 1000) -> bytes:
    """3 kB of nested array32 headers each declaring 2**32-1 items (allocates on read if unbounded)."""
    return b"\x81\xa1a" + b"\xdd\xff\xff\xff\xff" * levels


def adversarial_frames() -> dict[str, bytes]:
    """Valid or malformed msgpack frames that are expensive to decode naively (~3-4 MB each, the
    issue's size; what a frame costs to *receive* grows with its size, whatever its content)."""
    small = 4000  # items per container: under the decoder's per-container limit (4096)
    maps = msgpack.packb({"a": [[{}] * small] * 720})
    return {
        "2.9 MB of empty maps (issue)": empty_maps_frame(),
        "2.9 MB of empty maps, short lists": maps,
        "2.9 MB of empty lists, short lists": msgpack.packb({"a": [[[]] * small] * 720}),
        "2.9 MB of small ints, short lists": msgpack.packb({"a": [[0] * small] * 720}),
        "3 MB of distinct short strings": msgpack.packb({"a": [[str(i) for i in range(small)]] * 130}),
        "3 MB of maps with 1000 keys": msgpack.packb({"a": [{f"k{i}": 0 for i in range(1000)}] * 500}),
        "4 MB of nested scalars": nested_scalars_frame(),
        "nested length-header bomb": header_bomb_frame(),
        "deep nesting (1000 levels)": b"\x81\xa1a" + b"\x91" * 1000 + b"\xc0",
        "truncated 2.9 MB of maps": maps[:-1000],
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


def _fleet_main(url: str, n: int, hz: float, conn: Any) -> None:
    """Child process: ``n`` paced robots; answers "samples" and "stop" on ``conn``."""
    try:
        robots = [PacedRobot(url, hz=hz).start() for _ in range(n)]
    except BaseException as exc:  # noqa: BLE001  (reported to the parent)
        conn.send(("error", repr(exc)))
        return
    conn.send(("ready", None))
    while True:
        msg = conn.recv()
        if msg == "samples":
            conn.send(("samples", [x for r in robots for x in r.samples]))
        else:
            errors = []
            for r in robots:
                try:
                    r.stop()
                except AssertionError as exc:
                    errors.append(str(exc))
            conn.send(("stopped", ([x for r in robots for x in r.samples], errors)))
            return


class BystanderFleet:
    """Paced robots in a **child process**: what the test process does (sending a 100 MB body,
    masking a 12 MB frame) never shows in their round trips; only the proxy does.

    perf_counter is the system-wide monotonic clock on Linux, so the child's send times and the
    test's attack windows are on one time axis.
    """

    def __init__(self, url: str, n: int = 3, hz: float = 20.0) -> None:
        import multiprocessing

        self.hz = hz
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_fleet_main, args=(url, n, hz, child), daemon=True)
        self._samples: list[tuple[float, float]] = []

    def start(self) -> BystanderFleet:
        self._proc.start()
        if not self._conn.poll(60):
            raise RuntimeError("bystander robots did not start")
        kind, detail = self._conn.recv()
        if kind != "ready":
            raise RuntimeError(f"bystander robots failed: {detail}")
        return self

    def latencies(self, t0: float, t1: float) -> list[float]:
        """Round trips (s) of the requests the robots sent in [t0, t1] (perf_counter)."""
        self._conn.send("samples")
        _, self._samples = self._conn.recv()
        return [rt for ts, rt in self._samples if t0 <= ts <= t1]

    def stop(self) -> None:
        self._conn.send("stop")
        _, (self._samples, errors) = self._conn.recv()
        self._proc.join(10)
        if errors:
            raise AssertionError(f"bystander robots failed: {errors}")


@contextmanager
def bystanders(url: str, n: int = 3, hz: float = 20.0) -> Iterator[BystanderFleet]:
    fleet = BystanderFleet(url, n, hz).start()
    try:
        yield fleet
    finally:
        fleet.stop()


def quiet_median(fleet: BystanderFleet, seconds: float = 0.6) -> float:
    """Median round trip (s) of the fleet over the next ``seconds`` (nothing else going on)."""
    t0 = time.perf_counter()
    time.sleep(seconds)
    lat = fleet.latencies(t0, time.perf_counter())
    assert lat, "bystanders sent nothing"
    return float(np.median(lat))


def disturbance(fleet: BystanderFleet, t0: float, t1: float, baseline: float) -> float:
    """Worst round trip among requests sent in [t0, t1], minus the quiet median (s).

    A request sent shortly before t0 can also be held up: the window is widened by one period.
    """
    lat = fleet.latencies(t0 - 1.0 / fleet.hz, t1)
    assert lat, "bystanders sent nothing in the window"
    return max(lat) - baseline


# --------------------------------------------------------------------------------------- upstreams


def compliant_answer(index: int, path: str = "/") -> bytes:
    return wire.packb({"actions": compliant(index)})


ABORT = object()  # an answer that aborts the TCP connection (a policy server that died)


class ScriptedUpstream:
    """openpi-protocol upstream whose answer to request ``index`` of a connection on ``path`` is
    ``answer(index, path) -> bytes | str | None | ABORT`` (a str is openpi's error text frame,
    None: never answer, ABORT: drop the connection). ``delay(index, path)`` seconds before each
    answer (asyncio sleep). While ``hang_handshakes(path)`` is true, new connections on ``path``
    hang in the opening handshake (a policy server that accepts TCP and never answers)."""

    def __init__(self, answer: Callable[[int, str], Any] | None = None, *,
                 delay: Callable[[int, str], float] | None = None,
                 hang_handshakes: Callable[[str], bool] | None = None,
                 metadata: dict[str, Any] | None = None) -> None:
        self.answer = answer or compliant_answer
        self.hang_handshakes = hang_handshakes or (lambda path: False)
        self.delay = delay or (lambda index, path: 0.0)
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
        path = ws.request.path if ws.request is not None else "/"
        await ws.send(wire.packb(self.metadata))
        index = 0
        try:
            async for _ in ws:
                self.requests += 1
                delay = self.delay(index, path)
                if delay:
                    await asyncio.sleep(delay)
                answer = self.answer(index, path)
                if answer is None:  # hang: never answer this connection again (until it closes)
                    await ws.wait_closed()
                    return
                if answer is ABORT:
                    ws.transport.abort()
                    return
                await ws.send(answer)
                index += 1
        except Exception:  # noqa: BLE001  (the proxy dropped the connection)
            pass

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async def process_request(connection: ServerConnection, request: Any) -> Any:
            while self.hang_handshakes(request.path):
                await asyncio.sleep(0.05)
            if request.path == "/healthz":  # as openpi's server answers it (the proxy's /readyz asks)
                return connection.respond(http.HTTPStatus.OK, "OK\n")
            return None

        async with serve(self._handler, "127.0.0.1", self.port, compression=None, max_size=None,
                         process_request=process_request) as server:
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


# --------------------------------------------------------------------------------------- large frames


def _large_observation_main(url: str, shape: tuple[int, ...], conn: Any) -> None:
    """Child process: connect to ``url``, send one valid observation with a uint8 ``image`` of
    ``shape``, report ("answered" | what came back, frame bytes, seconds from send to answer)."""
    try:
        frame = wire.packb({**observation(0), "image": np.zeros(shape, np.uint8)})
        with websockets.sync.client.connect(url, compression=None, max_size=None, open_timeout=10) as ws:
            ws.recv(timeout=10)
            conn.send("connected")
            conn.recv()  # go
            t0 = time.perf_counter()
            ws.send(frame)
            reply = ws.recv(timeout=60)
            seconds = time.perf_counter() - t0
        answer = wire.unpackb(reply) if isinstance(reply, bytes) else reply
        ok = isinstance(answer, dict) and "actions" in answer
        conn.send(("answered" if ok else repr(answer)[:80], len(frame), seconds))
    except BaseException as exc:  # noqa: BLE001  (reported to the parent)
        conn.send((f"failed: {exc!r}", 0, 0.0))


class LargeObservationSender:
    """A robot in a **child process** that sends one large valid observation when ``send()`` is
    called: building and masking the frame (tens of ms for 48 MB) never runs in the test process,
    whose threads serve the scripted upstream."""

    def __init__(self, url: str, shape: tuple[int, ...]) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_large_observation_main, args=(url, shape, child), daemon=True)
        self._proc.start()
        if not self._conn.poll(60):
            raise RuntimeError("the large-observation robot did not connect")
        first = self._conn.recv()
        if first != "connected":
            raise RuntimeError(f"the large-observation robot failed: {first}")

    def send(self) -> tuple[str, int, float]:
        """(``"answered"`` or what came back, frame bytes, seconds from send to answer)."""
        self._conn.send("go")
        if not self._conn.poll(90):
            raise RuntimeError("no answer to the large observation")
        result = self._conn.recv()
        self._proc.join(10)
        return result
