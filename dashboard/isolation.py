"""Child-process isolation of the Rerun sink (``RerunSink(isolation="process")``, the default).

Why: measured with bench/dashboard.py, the in-process worker's Python/SDK work (~20 ms per batch for
an ALOHA-sized session) held the proxy's GIL long enough to add ~35-50 % to the median round trip.
In the child process that work never touches the proxy's GIL.

Parent side (``ChildProcess``): a forwarding thread takes batches from the sink's bus subscription,
adds contract bounds from the resolver (it may use the proxy's store, so it runs here), pickles them
into a pipe and reads the child's counter reports. A full pipe blocks only that thread, so the
subscription still drops-oldest and counts. An empty frame ends the stream.

Child side (``child_main``): a thread-mode ``RerunSink`` whose event source is the pipe
(``PipeSource``); it reports ``("ready", error)``, then ``("stats", counters)`` at most every 0.5 s and
``("final", counters)`` when it has drained and finalised its outputs. It runs at ``nice`` +10, so on a
saturated machine the proxy wins the CPU.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import pickle
import threading
import time
from typing import TYPE_CHECKING, Any

from safecontract.proxy.service.events import Event, EventBus

if TYPE_CHECKING:
    from safecontract.dashboard.sink import RerunSink

log = logging.getLogger("safecontract.dashboard")


def with_bounds(ev: Event, sink: RerunSink) -> Event:
    """session_start with ``contract_bounds`` and ``contract_panel`` from the sink's resolver (a new event;
    payloads are shared)."""
    p = ev.payload
    resolver = sink.contract_resolver
    if ev.kind != "session_start" or resolver is None or p.get("monitor_only") or "contract_panel" in p:
        return ev
    try:
        c = resolver(p.get("contract"), p.get("contract_version"))
    except Exception:
        log.exception("Rerun sink: contract_resolver failed for %s", p.get("contract"))
        return ev
    if c is None:
        return ev
    bounds = p.get("contract_bounds") or {"lower": c.lower.tolist(), "upper": c.upper.tolist(),
                                          "joint_names": list(c.joint_names) if c.joint_names else None}
    # A new payload dict: published payloads are shared and must never be mutated. The session panel's
    # part of the contract goes along (panel.py): the child has no store to ask.
    from safecontract.dashboard.panel import contract_summary

    return Event(ev.seq, ev.kind, ev.session_id, ev.time,
                 {**p, "contract_bounds": bounds, "contract_panel": contract_summary(c.to_dict())})


class ChildProcess:
    """The parent side of the sink's child process: start, forward, read counters, stop."""

    def __init__(self, sink: RerunSink) -> None:
        self.sink = sink
        self.conn: Any = None  # parent end of the pipe
        self.proc: Any = None  # multiprocessing.Process
        self.thread: threading.Thread | None = None

    def start(self) -> BaseException | None:
        """Start the child and the forwarding thread; the child's start-up error, if any."""
        sink = self.sink
        ctx = mp.get_context("spawn")  # never fork a process that runs threads and an event loop
        self.conn, child_conn = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=child_main, args=(child_conn, sink.child_config()), name="rerun-sink",
                                daemon=True)
        self.proc.start()
        child_conn.close()
        if not self.conn.poll(sink.startup_timeout_s):
            raise RuntimeError(f"Rerun sink process did not start within {sink.startup_timeout_s:g} s")
        kind, error = self.conn.recv()
        if kind != "ready" or error is not None:
            return RuntimeError(str(error))
        self.thread = threading.Thread(target=self.forward, name="rerun-sink-forward", daemon=True)
        self.thread.start()
        return None

    def forward(self) -> None:
        """Bus subscription -> pickled batches -> pipe, until the sink stops. Blocks only itself."""
        sink = self.sink
        sub = sink._sub
        assert sub is not None
        while True:
            batch = sub.get_batch(sink.max_batch, timeout=0.1)
            if batch:
                batch = [with_bounds(ev, sink) for ev in batch]
                try:
                    data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                except Exception:
                    sink.errors += len(batch)
                    log.exception("Rerun sink: could not pickle a batch of %d events", len(batch))
                    continue
                try:
                    self.conn.send_bytes(data)
                except (OSError, EOFError, ValueError):
                    log.error("Rerun sink process is gone; the dashboard stops (events are now dropped)")
                    return
            self.poll()
            if sink._stop.is_set():
                if not batch and len(sub) == 0:
                    break
                if time.monotonic() > sink._stop_deadline:
                    sink.discarded_on_close += len(sub.get_batch(sink.queue_size, timeout=0))
                    break
            elif batch:
                sink._stop.wait(min(sink.batch_interval_s, 0.05))  # fewer, larger pipe writes
        try:
            self.conn.send_bytes(b"")  # end of stream: the child drains, finalises, reports
        except (OSError, EOFError, ValueError):
            pass

    def poll(self) -> bool:
        """Copy the child's counter reports onto the sink; True once its final report arrived."""
        sink = self.sink
        final = False
        try:
            while self.conn.poll(0):
                kind, stats = self.conn.recv()
                sink.events_logged, sink.batches = stats["events_logged"], stats["batches"]
                sink.errors = max(sink.errors, stats["errors"])
                sink.sessions_skipped = stats["sessions_skipped"]
                final = final or kind == "final"
        except (OSError, EOFError):
            return True
        return final

    def stop(self, deadline: float) -> None:
        """Wait (until the monotonic ``deadline``) for the child's final report, then reap it."""
        done = False
        while not done and time.monotonic() < deadline and self.proc.is_alive():
            done = self.poll()
            if not done:
                self.conn.poll(0.05)
        self.poll()
        self.proc.join(max(0.0, deadline - time.monotonic()))
        if self.proc.is_alive():
            log.error("Rerun sink process did not finish in time; killing it (outputs may be incomplete)")
            self.proc.kill()
            self.proc.join(5)
        self.conn.close()


class PipeSource:
    """The child process's event source: pickled batches from the parent's forwarding thread."""

    def __init__(self, conn: Any, sink: RerunSink) -> None:
        self._conn = conn
        self._sink = sink
        self.dropped = 0  # the parent's subscription counts drops

    def get_batch(self, max_items: int, timeout: float | None = None) -> list[Event]:
        try:
            if not self._conn.poll(timeout):
                return []
            data = self._conn.recv_bytes()
        except (OSError, EOFError):  # the parent died: finish what we have
            data = b""
        if not data:
            self._sink.request_stop(now=True)
            return []
        return pickle.loads(data)  # noqa: S301 (our own parent process, over a private pipe)

    def __len__(self) -> int:
        try:
            return 1 if self._conn.poll(0) else 0
        except (OSError, EOFError):
            return 0

    def stats(self) -> dict[str, int]:
        return {"queued": len(self), "enqueued": 0, "dropped": 0, "taken": 0, "maxsize": 0}


def child_main(conn: Any, cfg: dict[str, Any]) -> None:
    """Entry point of the sink's child process: the thread-mode worker, fed by the pipe."""
    from safecontract.dashboard.sink import RerunSink

    try:
        os.nice(10)  # on a busy machine the proxy must win the CPU; the dashboard may fall behind
    except (AttributeError, OSError):
        pass
    grpc_port, spawn_url = cfg.pop("grpc_port"), cfg.pop("spawn_url")
    sink = RerunSink(EventBus(), cfg.pop("outputs"), isolation="thread", **cfg)
    sink._grpc_port, sink._spawn_url = grpc_port, spawn_url
    sink._sub = PipeSource(conn, sink)
    last = [0.0]

    def report() -> None:
        now = time.monotonic()
        if now - last[0] >= 0.5:
            last[0] = now
            conn.send(("stats", sink.worker_stats()))

    sink._on_batch = report
    sink._run(on_ready=lambda exc: conn.send(("ready", None if exc is None else f"{type(exc).__name__}: {exc}")))
    try:
        conn.send(("final", sink.worker_stats()))
    except (OSError, EOFError):
        pass


__all__ = ["ChildProcess", "PipeSource", "child_main", "with_bounds"]
