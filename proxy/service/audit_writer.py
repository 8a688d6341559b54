"""``AuditWriter``: the thread that commits audited events to the ``Store`` (see store.py)."""

from __future__ import annotations

import logging
import threading
import time

from safecontract.proxy.service.events import EventBus, Subscription
from safecontract.proxy.service.store import AUDIT_KINDS, Store

log = logging.getLogger("safecontract.proxy.store")


class AuditWriter:
    """Thread that drains an EventBus subscription into the Store in batched transactions.

    The same thread keeps the store up (never the event loop): it heartbeats the store's instance
    every ``heartbeat_s``, and every ``maintenance_s`` applies the audit retention
    (``max_rows`` / ``max_age_s``, 0 = unbounded) and closes sessions that a proxy that is gone
    left open. With ``rollouts`` it also stores the rollout each chunk event carries (``--record-rollouts``).
    """

    def __init__(
        self,
        store: Store,
        bus: EventBus,
        *,
        flush_interval: float = 0.05,
        queue_size: int = 200_000,
        batch_size: int = 2000,
        max_rows: int = 0,
        max_age_s: float = 0.0,
        heartbeat_s: float = 2.0,
        maintenance_s: float = 60.0,
        rollouts: bool = False,
    ) -> None:
        self.store = store
        self.max_rows = max_rows
        self.max_age_s = max_age_s
        self.heartbeat_s = heartbeat_s
        self.maintenance_s = maintenance_s
        self.pruned = 0
        self.flush_interval = flush_interval
        self.batch_size = batch_size
        # rollouts: the chunk events too (their recorded rollout, never an audit row: Store.write_events)
        kinds = (*AUDIT_KINDS, "chunk") if rollouts else AUDIT_KINDS
        self.sub: Subscription = bus.subscribe("audit", maxsize=queue_size, kinds=kinds)
        self._done = 0  # events committed or failed (monotone); compared with sub.enqueued
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self.errors = 0
        self.written = 0
        self._thread = threading.Thread(target=self._run, name="safecontract-audit", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _upkeep(self, now: float, last: list[float]) -> None:
        """Heartbeat and retention when due (``last`` = [heartbeat, maintenance] times)."""
        try:
            if now - last[0] >= self.heartbeat_s:
                last[0] = now
                self.store.heartbeat()
            if now - last[1] >= self.maintenance_s:
                last[1] = now
                self.pruned += self.store.prune_audit(max_rows=self.max_rows, max_age_s=self.max_age_s)
                self.store.close_orphaned_sessions()
        except Exception:  # a disk error must not kill the writer
            self.errors += 1
            log.exception("audit writer: store upkeep failed")

    def _run(self) -> None:
        last = [time.monotonic(), time.monotonic()]  # the service ran both just before start()
        while True:
            self._upkeep(time.monotonic(), last)
            batch = self.sub.get_batch(self.batch_size, timeout=self.flush_interval)
            if batch:
                started = time.monotonic()
                try:
                    self.written += self.store.write_events(batch)
                except Exception:  # a bad payload or disk error must not kill the writer
                    self.errors += 1
                    log.exception("audit writer: could not write %d events", len(batch))
                with self._cond:
                    self._done += len(batch)
                    self._cond.notify_all()
                # At most one commit per flush_interval: events that trickle in (one per chunk)
                # are batched instead of waking this thread (and taking the GIL) for each.
                rest = self.flush_interval - (time.monotonic() - started)
                if rest > 0 and not self._stop.is_set():
                    self._stop.wait(rest)
            elif self._stop.is_set():
                return

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every audited event published before this call is committed."""
        target = self.sub.enqueued
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._done + self.sub.dropped < target:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(min(remaining, 0.05))
        return True

    def stop(self, timeout: float = 5.0) -> None:
        """Flush what is queued, then end the thread."""
        self.flush(timeout)
        self._stop.set()
        self.sub.close()
        if self._thread.is_alive():
            self._thread.join(timeout)
