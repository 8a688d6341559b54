"""In-process event bus of the proxy service.

The robot sessions (robot_session.py) publish what happens on every robot connection; the audit
store, the Prometheus metrics and the Rerun sink (``safecontract.dashboard``) subscribe. The rules
that keep the control loop fast:

- ``EventBus.publish`` never blocks and never raises on a full queue: it appends to each
  subscriber's bounded deque (``collections.deque(maxlen=...)``), so a full queue silently drops
  its **oldest** item, and the drop is counted (``Subscription.dropped``, ``EventBus.stats()``,
  Prometheus ``safecontract_event_drops_total``).
- Publishing is thread-safe (one short lock per subscriber); consumers are usually threads that
  call ``Subscription.get_batch``. The payload objects are shared, never copied: subscribers must
  treat them (and the ndarrays in them) as read-only.

Event payloads (``Event.payload``; every event also has ``seq``, ``kind``, ``session_id``, ``time``
= Unix seconds). Arrays are numpy, everything else JSON-safe builtins:

``session_start``
    ``{"contract": str|None, "contract_version": int|None, "mode": str, "exec_steps": int|None,
    "upstream": str, "peer": str, "path": str, "monitor_only": bool, "samples": int, "upstream_metadata": dict,
    "contract_bounds": {"lower": [..], "upper": [..], "joint_names": [..] | None} | None}``
``chunk`` (one per answered request, holds included)
    ``{"chunk": int, "raw": ndarray (H, D) | None, "enforced": ndarray (H, D),
    "report": dict (ChunkReport.to_dict()), "proxy_timing": {"upstream_ms", "guard_ms", "total_ms"},
    "fault": dict | None, "mode": str[, "samples": dict]}``. ``raw`` is None when no upstream chunk existed (fault,
    latched); ``enforced`` is exactly what the robot received. ``samples`` (sample dispersion on, samples.py):
    ``{"n", "received", "missing", "busy", "late", "failed", "extra_inferences", "extra_wait_ms",
    "sample_dispersion_mmd", "sample_dispersion_entropy"}`` (NaN = no value), as in the robot's ``safety``.
    ``rollout`` (``--record-rollouts`` only; stored by the audit writer in ``rollout_chunks``, never an audit row):
    ``{"episode": int, "policy": str | None, "raw": list (H, D) | None, "executed": int | None,
    "observation": {key: list}}``.
``violation`` (one per chunk that had violations, not one per violation)
    ``{"chunk": int, "step_start": int, "counts": {kind: n}, "total": int,
    "violations": [Violation.to_dict(), ...] (first 16), "truncated": bool}``
``hold``
    ``{"chunk": int, "reason": str, "source": "guard" | "fault" | "latched"}``
``fault`` (the watchdog tripped; the session is now latched)
    ``{"chunk": int, "kind": "timeout" | "disconnected" | "invalid_response" | "upstream_error" |
    "guard_error", "message": str, "upstream": str}`` (an upstream unreachable at connect time is
    not a fault: the robot's upgrade is refused with HTTP 503 and no session exists)
``alarm``
    ``{"chunk": int, "source": "detector" | "fault", "detector": dict | None, "message": str}``
``reset`` (``POST /v1/sessions/{id}/reset``)
    ``{"cleared_fault": dict | None, "reconnected": bool, "episode": int}``
``outcome`` (``POST /v1/sessions/{id}/outcome``)
    ``{"success": bool, "steps": int, "coverage": float | None, "episode": int}``
``session_end``
    ``{"reason": str, "chunks": int, "holds": int, "violations": int, "alarms": int, "faulted": bool,
    "duration_s": float, "summary": dict, "samples": dict | None}`` (``samples``: ``ExtraSamples.summary()``)
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

EVENT_KINDS: tuple[str, ...] = (
    "session_start",
    "chunk",
    "violation",
    "hold",
    "fault",
    "alarm",
    "reset",
    "outcome",
    "session_end",
)


@dataclass(frozen=True, slots=True)
class Event:
    """One thing that happened. ``seq`` is strictly increasing per bus (publication order)."""

    seq: int
    kind: str
    session_id: str
    time: float
    payload: dict[str, Any] = field(default_factory=dict)


class Subscription:
    """A subscriber's bounded queue. Full queue: the oldest event is dropped and counted."""

    def __init__(self, bus: EventBus, name: str, maxsize: int, kinds: frozenset[str] | None) -> None:
        if maxsize < 1:
            raise ValueError(f"subscription {name!r}: maxsize must be >= 1, got {maxsize}")
        self.name = name
        self.maxsize = maxsize
        self.kinds = kinds
        self._bus = bus
        self._queue: deque[Event] = deque(maxlen=maxsize)
        self._cond = threading.Condition(threading.Lock())
        self.enqueued = 0  # events offered to this queue (accepted, including later-dropped ones)
        self.dropped = 0  # oldest events pushed out of a full queue
        self.dropped_by_session: dict[str, int] = {}  # the same drops, by the dropped event's session
        self.taken = 0  # events handed to the consumer
        self.closed = False
        self._waiters = 0  # consumers blocked in get_batch; notify only then (saves a syscall per event)

    def _offer(self, event: Event) -> None:
        if self.kinds is not None and event.kind not in self.kinds:
            return
        with self._cond:
            if len(self._queue) == self.maxsize:
                self.dropped += 1  # deque(maxlen) discards the leftmost (oldest) on append
                sid = self._queue[0].session_id
                self.dropped_by_session[sid] = self.dropped_by_session.get(sid, 0) + 1
            self._queue.append(event)
            self.enqueued += 1
            if self._waiters:
                self._cond.notify()

    def get(self, timeout: float | None = None) -> Event | None:
        """The next event, or None after ``timeout`` seconds (or when closed and empty)."""
        batch = self.get_batch(1, timeout)
        return batch[0] if batch else None

    def get_batch(self, max_items: int, timeout: float | None = None) -> list[Event]:
        """Up to ``max_items`` events; waits up to ``timeout`` s for the first one."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._queue and not self.closed:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return []
                self._waiters += 1
                try:
                    self._cond.wait(remaining)
                finally:
                    self._waiters -= 1
            out: list[Event] = []
            while self._queue and len(out) < max_items:
                out.append(self._queue.popleft())
            self.taken += len(out)
            return out

    def __len__(self) -> int:
        with self._cond:
            return len(self._queue)

    def close(self) -> None:
        """Stop receiving events and wake any waiting consumer."""
        self._bus.unsubscribe(self)
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def stats(self) -> dict[str, int]:
        with self._cond:
            return {
                "queued": len(self._queue),
                "enqueued": self.enqueued,
                "dropped": self.dropped,
                "taken": self.taken,
                "maxsize": self.maxsize,
            }


class EventBus:
    """Fan-out of events to bounded subscriber queues; ``publish`` never blocks the caller."""

    def __init__(self) -> None:
        self._subs: tuple[Subscription, ...] = ()
        self._lock = threading.Lock()
        self._seq = itertools.count(1)
        self.last_seq = 0
        self.published = 0

    def subscribe(
        self, name: str, *, maxsize: int = 4096, kinds: Iterable[str] | None = None
    ) -> Subscription:
        """A new queue that receives every later event (or only ``kinds``)."""
        kind_set = None if kinds is None else frozenset(kinds)
        if kind_set is not None and not kind_set <= set(EVENT_KINDS):
            raise ValueError(f"unknown event kinds {sorted(kind_set - set(EVENT_KINDS))}; known: {EVENT_KINDS}")
        sub = Subscription(self, name, maxsize, kind_set)
        with self._lock:
            # Copy-on-write tuple: publish iterates a snapshot without taking the bus lock.
            self._subs = (*self._subs, sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs = tuple(s for s in self._subs if s is not sub)

    def publish(self, kind: str, session_id: str, payload: dict[str, Any] | None = None) -> Event:
        """Deliver an event to every subscriber queue (non-blocking) and return it."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}; known: {EVENT_KINDS}")
        with self._lock:
            seq = next(self._seq)
            self.last_seq = seq
            self.published += 1
            subs = self._subs
        event = Event(seq, kind, session_id, time.time(), payload if payload is not None else {})
        for sub in subs:
            sub._offer(event)
        return event

    @property
    def subscriptions(self) -> tuple[Subscription, ...]:
        return self._subs

    def stats(self) -> dict[str, dict[str, int]]:
        """Per-subscriber queue statistics (name -> queued/enqueued/dropped/taken/maxsize)."""
        return {s.name: s.stats() for s in self._subs}

    def drops_for_session(self, session_id: str) -> dict[str, int]:
        """Events of one session dropped by each subscriber (e.g. a slow dashboard); 0s included."""
        return {s.name: s.dropped_by_session.get(session_id, 0) for s in self._subs}
