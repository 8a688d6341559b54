"""Sample dispersion's upstream side: N − 1 extra upstream connections of one robot session.

With ``samples: N`` > 1 (a contract's ``metadata["samples"]``, else ``safecontract proxy --samples N``) a
``GuardedSession`` asks the policy server for N answers to every observation: its own connection (the robot's
answer, enforced exactly as with N = 1) and N − 1 extra connections owned by an ``ExtraSamples``, opened
lazily (on the first request, and again after one failed) through the session's connector with the same
path and handshake (the upstream's metadata frame is read and dropped).

Per request (``launch`` before the robot's own exchange, ``collect`` after its answer):

- every idle extra connection gets the robot's request bytes at once, in parallel with the robot's own; an
  extra still busy with an earlier request (a late answer) skips this one (counted ``busy``);
- the only change made to the bytes: an observation carrying an int ``"seed"`` (an episode start) is sent to
  extra i with ``seed`` replaced by ``derived_seed(seed, i)``, else a seeded policy would give N copies of one
  sample (msgpack-numpy bodies; other codecs go verbatim);
- after the robot's answer arrived, the extra answers are awaited for at most ``samples_wait`` seconds
  (``--samples-wait``, default 0.05): the robot never waits longer than that for them; an answer not there
  by then is ``late`` (its exchange goes on in the background, its answer is discarded and the connection
  is idle again), one that failed (connect, disconnect, error, invalid or wrongly shaped answer, over the
  upstream deadline) is ``failed``: its connection is dropped and reopened on a later request. Nothing an
  extra connection does reaches the robot's session: no fault, no hold, no latch.

``collect`` returns the (N, H, D) float64 sample set (row 0 the robot's raw chunk, a missing sample NaN) and
the cost ``{n, received, missing, busy, late, failed, extra_inferences, extra_wait_ms}``.

Note: a policy server whose connections share one random generator (LeRobot checkpoints seed torch's global
generator per reset) makes the robot's chunk a different draw than at N = 1 (the extra samples consume the same
stream); a policy with its own generator per connection (the fault profiles) gives the robot exactly its
N = 1 chunk. An extra connection opened mid-episode starts a fresh policy instance that did not see the
episode's earlier observations.
"""

from __future__ import annotations

import asyncio
import logging
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from safecontract.proxy.service import cooperative
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.robot_body import MSGPACK_NUMPY, RobotBody
from safecontract.proxy.service.upstream import UpstreamClient, UpstreamConnector, check_response
from safecontract.wire import msgpack_numpy as wire

log = logging.getLogger("safecontract.proxy")

__all__ = ["ExtraSamples", "SampleRound", "derived_seed"]


def derived_seed(seed: int, index: int) -> int:
    """The seed extra connection ``index`` (1..N−1) gets for a robot's ``seed``: non-negative, < 2**31, a
    deterministic function of both (a run is reproducible), different for every index."""
    return zlib.crc32(f"{int(seed)}:{int(index)}".encode()) & 0x7FFFFFFF


@dataclass
class _Slot:
    index: int                                   # 1..N−1
    conn: UpstreamClient | None = None
    task: asyncio.Task[np.ndarray | None] | None = None   # the exchange in flight (None = idle)
    fresh: bool = True                           # the connection's first answer is due (warm-up deadline)
    opened: int = 0
    failures: int = 0


@dataclass
class SampleRound:
    """The extra exchanges of one request (``ExtraSamples.launch``)."""

    tasks: dict[int, asyncio.Task[np.ndarray | None]]   # slot index -> its exchange
    busy: int                                           # slots skipped: still answering an earlier request


class ExtraSamples:
    """The N − 1 extra upstream connections of one session (module docstring). One request at a time (the
    session's lock); every method runs on the event loop."""

    def __init__(self, n: int, connector: UpstreamConnector, *, path: str | None, headers: dict[str, str] | None,
                 config: ProxyConfig, clock: Callable[[], float] = time.perf_counter) -> None:
        self.n = int(n)
        self.connector = connector
        self.path = path
        self.headers = headers
        self.config = config
        self.clock = clock
        self.wait_s = float(config.samples_wait)
        self._limits = config.wire_limits()
        self._slots = [_Slot(i) for i in range(1, self.n)]
        #: totals over the session (GET /v1/sessions, the session_end event)
        self.totals = {"extra_inferences": 0, "received": 0, "missing": 0, "failed": 0, "late": 0, "busy": 0,
                       "connections_opened": 0}

    async def launch(self, observation: Mapping[str, Any], body: RobotBody) -> SampleRound:
        """Start the extra exchanges of this request on every idle slot (returns at once)."""
        bodies = await self._bodies(observation, body)
        tasks: dict[int, asyncio.Task[np.ndarray | None]] = {}
        busy = 0
        for slot in self._slots:
            if slot.task is not None:
                busy += 1
                continue
            task = asyncio.get_running_loop().create_task(self._exchange(slot, bodies[slot.index]))
            slot.task = task
            task.add_done_callback(lambda _t, s=slot: setattr(s, "task", None))
            tasks[slot.index] = task
        return SampleRound(tasks, busy)

    async def collect(self, rnd: SampleRound, raw: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Wait (at most ``samples_wait`` s) for this round's answers; the (N, H, D) sample set and its cost."""
        t0 = self.clock()
        pending = [t for t in rnd.tasks.values() if not t.done()]
        if pending:
            await asyncio.wait(pending, timeout=self.wait_s)
        wait_ms = (self.clock() - t0) * 1e3
        samples = np.full((self.n, *raw.shape), np.nan)
        samples[0] = raw
        received = failed = late = 0
        for index, task in rnd.tasks.items():
            if not task.done():
                late += 1
                continue
            result = task.result()
            if result is None or result.shape != raw.shape:
                failed += 1
                if result is not None:   # a wrongly shaped answer: that connection's policy is not this one
                    self._drop(self._slots[index - 1], "answered a chunk of another shape")
                continue
            samples[index] = result
            received += 1
        cost = {"n": self.n, "received": received + 1, "missing": self.n - 1 - received, "busy": rnd.busy,
                "late": late, "failed": failed, "extra_inferences": len(rnd.tasks), "extra_wait_ms": wait_ms}
        for key in ("extra_inferences", "failed", "late", "busy", "missing"):
            self.totals[key] += cost[key]
        self.totals["received"] += received
        return samples, cost

    def abandon(self, rnd: SampleRound) -> dict[str, Any]:
        """The cost of a round whose robot answer never came (a fault): its exchanges run on, none is used."""
        cost = {"n": self.n, "received": 0, "missing": self.n, "busy": rnd.busy, "late": len(rnd.tasks),
                "failed": 0, "extra_inferences": len(rnd.tasks), "extra_wait_ms": 0.0}
        for key in ("extra_inferences", "late", "busy"):
            self.totals[key] += cost[key]
        self.totals["missing"] += self.n - 1
        return cost

    def close(self) -> None:
        """Cancel what is in flight and drop every connection (without waiting)."""
        for slot in self._slots:
            if slot.task is not None:
                slot.task.cancel()
            if slot.conn is not None:
                slot.conn.drop()
                slot.conn = None

    def summary(self) -> dict[str, Any]:
        """``{"n", totals...}`` for the session record."""
        return {"n": self.n, **self.totals}

    # ------------------------------------------------------------------ internals

    async def _bodies(self, observation: Mapping[str, Any], body: RobotBody) -> dict[int, bytes | bytearray]:
        """What each slot sends: the robot's bytes, with a derived seed where the observation carries one."""
        seed = observation.get("seed")
        if isinstance(seed, np.ndarray) and seed.shape == ():
            seed = seed.item()
        if isinstance(seed, np.integer):
            seed = int(seed)
        if body.codec != MSGPACK_NUMPY or type(seed) is not int or seed < 0:
            return {slot.index: body.data for slot in self._slots}
        try:
            decoded = await cooperative.unpack(body.data, self._limits)
        except wire.DecodeError:   # the door validated it; should it still fail, send the bytes as they are
            return {slot.index: body.data for slot in self._slots}
        return {slot.index: wire.packb({**decoded, "seed": derived_seed(seed, slot.index)}) for slot in self._slots}

    async def _exchange(self, slot: _Slot, payload: bytes | bytearray) -> np.ndarray | None:
        """One extra sample: (re)connect if needed, send, parse; None on any failure (logged, counted, the
        connection dropped). Bounded by the upstream deadlines, never by the robot's wait."""
        cfg = self.config
        try:
            if slot.conn is None or not slot.conn.is_open:
                async with asyncio.timeout(cfg.upstream_connect_timeout + 1.0):
                    slot.conn = await self.connector.connect(headers=self.headers, path=self.path)
                slot.fresh = True
                slot.opened += 1
                self.totals["connections_opened"] += 1
            conn = slot.conn
            deadline = max(cfg.first_upstream_timeout, cfg.upstream_timeout) if slot.fresh else cfg.upstream_timeout
            async with asyncio.timeout(deadline):
                answer = await conn.exchange(payload)
                response = await conn.parse(answer)
            problem = check_response(response)
            if problem is not None:
                raise ValueError(f"invalid answer: {problem}")
            slot.fresh = False
            actions = np.asarray(response["actions"], dtype=np.float64)
            if not np.isfinite(actions).all():
                return None   # a NaN sample is a missing one (the robot's own chunk would be held)
            return actions
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001  (any failure of an extra sample stays here)
            self._drop(slot, f"{type(exc).__name__}: {exc}")
            return None

    def _drop(self, slot: _Slot, why: str) -> None:
        slot.failures += 1
        log.warning("extra sample connection %d failed (%s); it is reopened on a later request", slot.index,
                    why[:300])
        if slot.conn is not None:
            slot.conn.drop()
        slot.conn = None

