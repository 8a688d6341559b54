"""``ChunkStream``: the session seam for protocols that stream observations and poll action chunks.

LeRobot's async inference is such a protocol (docs/design/protocols.md §2): the robot sends
observations whenever its action queue runs low and, independently, long-polls for the next chunk;
an empty poll is normal. ``GuardedSession`` answers one request with one chunk, and its guard treats
every chunk it enforced as executed (the next chunk's velocity check starts where that one ends).
``ChunkStream`` joins the two without changing the session:

- ``offer(observation, body)``: an observation arrived. It waits in a slot of one (a newer one
  replaces it, as LeRobot's server keeps only the newest) until the upstream is free;
- one worker task forwards the slot's observation through ``session.answer`` (so one in, one out
  towards the upstream, the watchdog and the latch are the session's own) and keeps the answer;
- ``poll(timeout)``: the robot takes that answer (an enforced chunk, a guard hold or a watchdog
  hold with ``safety.fault``), or None when none came within ``timeout``. ``NoSafeHold`` from the
  session is raised here, so the robot gets its protocol's error, never an invented action;
- ``after_send(answer)``: once the door sent it, ``session.after_send`` runs (monitoring, events)
  and only then is the next observation forwarded: every chunk the guard enforced reached the robot
  before the next one is computed from a newer observation.

The door still owns the session: it calls ``session.close`` after ``ChunkStream.close``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Mapping
from typing import Any

from safecontract.proxy.service.robot_body import RobotBody
from safecontract.proxy.service.robot_session import Answer, GuardedSession, NoSafeHold

log = logging.getLogger("safecontract.proxy")


class ChunkStream:
    """Observations in (newest wins), enforced chunks out by polling, over one ``GuardedSession``."""

    def __init__(self, session: GuardedSession, *, clock: Callable[[], float] = time.perf_counter) -> None:
        self.session = session
        self.clock = clock
        self.dropped = 0  # observations replaced by a newer one before they were forwarded
        self._offered: tuple[Mapping[str, Any], RobotBody, float] | None = None
        self._has_offer = asyncio.Event()
        self._free = asyncio.Event()  # no answer outstanding: the next observation may go upstream
        self._free.set()
        # (answer, received_at) or the exception the next poll raises; at most one, by the _free gate
        self._ready: asyncio.Queue[tuple[Answer, float] | Exception] = asyncio.Queue(maxsize=1)
        self._worker = asyncio.get_running_loop().create_task(self._run(), name=f"chunk-stream-{session.id}")

    def offer(self, observation: Mapping[str, Any], body: RobotBody) -> None:
        """Queue one observation (``observation``: its ``reset`` / ``state_key`` values, as for
        ``session.answer``; ``body``: its bytes for the upstream); an older one still waiting is dropped."""
        if self._offered is not None:
            self.dropped += 1
        self._offered = (observation, body, self.clock())
        self._has_offer.set()

    async def poll(self, timeout: float) -> tuple[Answer, float] | None:
        """``(answer, received_at)`` for the newest observation forwarded, or None after ``timeout`` s.

        received_at: the ``clock()`` when that observation was offered (for ``after_send``). Raises
        NoSafeHold when the session had no safe action for it.
        """
        try:
            item = await asyncio.wait_for(self._ready.get(), timeout)
        except TimeoutError:
            return None
        if isinstance(item, Exception):
            raise item
        return item

    def after_send(self, answer: Answer, *, received_at: float | None = None) -> None:
        """The door sent ``answer``: monitoring and events run, then the next observation may go upstream."""
        try:
            self.session.after_send(answer, received_at=received_at)
        finally:
            self._free.set()

    async def close(self) -> None:
        """Stop forwarding (the door then closes the session)."""
        self._worker.cancel()
        try:
            await self._worker
        except asyncio.CancelledError:
            pass

    async def _run(self) -> None:
        while True:
            await self._free.wait()
            await self._has_offer.wait()
            observation, body, received_at = self._offered  # type: ignore[misc]
            self._offered = None
            self._has_offer.clear()
            self._free.clear()
            try:
                answer = await self.session.answer(observation, body, received_at=received_at)
            except NoSafeHold as exc:  # the session logged it; the robot gets its protocol's error
                self._fail(exc)
                continue
            except Exception as exc:  # a bug: the robot gets an error, the traceback stays in our log
                log.exception("session %s: a streamed observation failed", self.session.id)
                self._fail(exc)
                continue
            self._ready.put_nowait((answer, received_at))

    def _fail(self, exc: Exception) -> None:
        # Nothing was answered: the next observation may go at once (a latched fault holds, a missing
        # safe hold may be found once the robot reports its state).
        if self._ready.full():  # an error the robot has not polled yet: the newer one replaces it
            self._ready.get_nowait()
        self._ready.put_nowait(exc)
        self._free.set()


__all__ = ["ChunkStream"]
