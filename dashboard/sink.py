"""RerunSink: the live dashboard, a bounded, drop-oldest subscriber of the proxy's EventBus.

Threading rule (anchors.md §6 #18: a Rerun SDK that blocked the caller stalled a control loop):
the relay only ever calls ``EventBus.publish``, which appends to this sink's bounded deque and never
blocks. **Every** Rerun SDK call (creating the recording, sinks, blueprints, ``send_columns``,
flush, disconnect) happens on the sink's own worker thread, on a dedicated ``rr.RecordingStream``
(never the global one, so several sinks and tests coexist). A slow, stalled or absent viewer
therefore only backs up this sink's queue, whose oldest events are dropped and counted
(``RerunSink.dropped``).

The parts, one module each:

* this module: the sink's lifecycle (outputs and viewers up, worker loop, drain and close), counters;
* ``isolation.py``: by default (``isolation="process"``) the worker runs in a spawned **child
  process** fed through a pipe, so the SDK's CPU work never holds the proxy's GIL (why and how:
  its docstring). ``isolation="thread"`` keeps everything in-process (used inside the child, and
  automatically in daemonic processes, which multiprocessing forbids to have children);
* ``translate.py``: events -> rows of the entity tree (and where contract bounds come from);
* ``columns.py``: rows batched per entity: the worker takes up to ``max_batch`` events at a time
  and sends every entity's rows of the whole batch in **one** ``send_columns`` call (``layout.py``
  has the entity tree and budget);
* ``outputs.py``: output specs, the viewer processes, and the recording's SDK sinks.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from safecontract.dashboard.columns import ColumnWriter
from safecontract.dashboard.isolation import ChildProcess, PipeSource
from safecontract.dashboard.outputs import (
    OutputSpec,
    ViewerProcess,
    free_port,
    grpc_url,
    open_recording,
    spawn_viewer_command,
    wait_http,
    wait_port,
    web_viewer_command,
    web_viewer_url,
)
from safecontract.dashboard.translate import EventTranslator
from safecontract.proxy.service.events import Event, EventBus, Subscription

if TYPE_CHECKING:
    from safecontract.proxy.contract.model import Contract

log = logging.getLogger("safecontract.dashboard")


class RerunSink:
    """Live Rerun dashboard of an EventBus. ``start()`` it (or use ``with``), ``close()`` it.

    bus: the proxy's EventBus. outputs: OutputSpecs (or spec strings, e.g. ``"save run.rrd"``).
    queue_size: this sink's bounded queue (drop-oldest). max_batch: events per worker batch.
    contract / contract_resolver: where contract bounds come from (``translate.py``).
    joint_names: fallback joint names (else from contract_bounds, the contract, or j0..).
    memory_limit: the web gRPC server's buffer for late viewers, and a spawned viewer's memory limit.
    web_port / grpc_port: fixed loopback ports for ``web`` (default: free ports).
    batch_interval_s: the worker starts at most one batch per interval (the viewer's update rate),
        stretched so that it works at most a third of the time; larger batches cost less per event.
        The child process runs at ``nice`` +10, so on a saturated machine the proxy wins the CPU.
    isolation: ``"process"`` (default): all Rerun work runs in a child process; in the proxy only a
        forwarding thread pickles batches into a pipe (~20 µs per chunk event), so the SDK's CPU
        work never holds the proxy's GIL (measured: bench/dashboard.py). ``"thread"``: the worker
        thread runs in this process (cheaper to start; what the child process itself runs).
    worker_delay_s: **test hook**: the worker sleeps this long per event, simulating a slow viewer.
    """

    def __init__(
        self,
        bus: EventBus,
        outputs: Sequence[OutputSpec | str],
        *,
        app_id: str = "safecontract",
        recording_id: str | None = None,
        queue_size: int = 4096,
        max_batch: int = 512,
        contract: Contract | None = None,
        contract_resolver: Callable[[str | None, int | None], Contract | None] | None = None,
        joint_names: Sequence[str] | None = None,
        memory_limit: str = "512MiB",
        web_port: int | None = None,
        grpc_port: int | None = None,
        max_active_sessions: int = 64,
        startup_timeout_s: float = 20.0,
        batch_interval_s: float = 0.2,
        isolation: str = "process",
        worker_delay_s: float = 0.0,
    ) -> None:
        if isolation not in ("process", "thread"):
            raise ValueError(f"isolation must be 'process' or 'thread', got {isolation!r}")
        self.isolation = isolation
        self.outputs = [o if isinstance(o, OutputSpec) else OutputSpec.parse(o) for o in outputs]
        if not self.outputs:
            raise ValueError("RerunSink needs at least one output (web, spawn, connect URL, save FILE.rrd)")
        if sum(o.kind == "web" for o in self.outputs) > 1 or sum(o.kind == "spawn" for o in self.outputs) > 1:
            raise ValueError("at most one 'web' and one 'spawn' Rerun output")
        if queue_size < 1 or max_batch < 1:
            raise ValueError("queue_size and max_batch must be >= 1")
        self.bus = bus
        self.app_id = app_id
        self.recording_id = recording_id or str(uuid.uuid4())
        self.queue_size = queue_size
        self.max_batch = max_batch
        self.contract = contract
        self.contract_resolver = contract_resolver
        self.joint_names = list(joint_names) if joint_names is not None else None
        self.memory_limit = memory_limit
        self.max_active_sessions = max_active_sessions
        self.startup_timeout_s = startup_timeout_s
        self.worker_delay_s = worker_delay_s
        self.batch_interval_s = batch_interval_s
        self._web_port = web_port
        self._grpc_port = grpc_port

        self.web_url: str | None = None  # open this in a browser (web output)
        self.grpc_url: str | None = None  # the web output's gRPC server (a native viewer can connect too)
        self.files: list[Path] = [Path(o.arg) for o in self.outputs if o.kind == "save" and o.arg]

        self._sub: Subscription | PipeSource | None = None
        self._thread: threading.Thread | None = None
        self._child: ChildProcess | None = None  # isolation="process"
        self._on_batch: Callable[[], None] | None = None  # child: report counters to the parent
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._startup_error: BaseException | None = None
        self._procs: list[ViewerProcess] = []
        self._closed = False
        self._spawn_url: str | None = None
        self._stop_deadline = math.inf

        # Worker-thread state (never touched by other threads once started).
        self._writer = ColumnWriter()
        self._translator = EventTranslator(self._writer, contract=contract, contract_resolver=contract_resolver,
                                           joint_names=joint_names, max_active_sessions=max_active_sessions)

        # Counters (written by the worker, read anywhere).
        self.events_logged = 0
        self.batches = 0
        self.errors = 0
        self.sessions_skipped = 0
        self.discarded_on_close = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> RerunSink:
        """Subscribe, start the viewers and the worker; returns when the outputs are up."""
        if self._thread is not None:
            raise RuntimeError("RerunSink already started")
        # Subscribe first: events published while the viewers start are queued, not lost.
        self._sub = self.bus.subscribe(f"rerun:{self.recording_id[:8]}", maxsize=self.queue_size)
        try:
            if any(o.kind == "spawn" for o in self.outputs):
                port = free_port()
                proc = ViewerProcess(spawn_viewer_command(port, self.memory_limit), detach=True)
                self._procs.append(proc)
                wait_port(port, proc, timeout_s=self.startup_timeout_s)
                self._spawn_url = grpc_url(port)
            if any(o.kind == "web" for o in self.outputs):
                self._grpc_port = self._grpc_port or free_port()
                self.grpc_url = grpc_url(self._grpc_port)
            if self.isolation == "process" and mp.current_process().daemon:
                # multiprocessing forbids children of daemonic processes: run in-process instead.
                log.warning("Rerun sink: running in a daemonic process; using isolation='thread'")
                self.isolation = "thread"
            if self.isolation == "thread":
                self._thread = threading.Thread(target=self._run, name="rerun-sink", daemon=True)
                self._thread.start()
                if not self._ready.wait(self.startup_timeout_s):
                    raise RuntimeError(f"Rerun sink outputs did not start within {self.startup_timeout_s:g} s")
            else:
                self._child = ChildProcess(self)
                self._startup_error = self._child.start()
                self._thread = self._child.thread
            if self._startup_error is not None:
                raise RuntimeError(f"Rerun sink failed to start: {self._startup_error}") from self._startup_error
            if self.grpc_url is not None:
                web_port = self._web_port or free_port()
                proc = ViewerProcess(web_viewer_command(web_port, self.grpc_url))
                self._procs.append(proc)
                wait_http(f"http://127.0.0.1:{web_port}/", proc, timeout_s=self.startup_timeout_s)
                self.web_url = web_viewer_url(web_port, self.grpc_url)
        except BaseException:
            self.close()
            raise
        return self

    def close(self, timeout_s: float = 15.0) -> None:
        """Drain what is queued (up to 3 s), flush and finalise every output, stop the web viewer.

        Idempotent; returns within about ``timeout_s``. A gRPC peer that never answered costs the
        SDK's own ~5 s final connection attempt before the .rrd files are finalised, hence the
        default. A ``spawn`` viewer window stays open (it is the user's).
        """
        if self._closed:
            return
        self._closed = True
        t0, backlog = time.monotonic(), self.queued
        if self._sub is not None:
            self._sub.close()  # unsubscribe: the relay's later events no longer reach this queue
        self._stop_deadline = time.monotonic() + min(3.0, timeout_s / 4)
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("Rerun sink worker did not stop within %.1f s; abandoning it (outputs may be incomplete)",
                          timeout_s)
        if self._child is not None and self._child.proc is not None:
            self._child.stop(deadline)
        for proc in self._procs:
            proc.stop()
        took = time.monotonic() - t0
        if took > 5.0:  # a slow close holds up whoever stops the proxy: say why
            log.warning("Rerun sink took %.1f s to close (%d events queued here at close; the outputs are flushed "
                        "and finalised after the queue drains)", took, backlog)

    def __enter__(self) -> RerunSink:
        return self.start() if self._sub is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ stats
    @property
    def dropped(self) -> int:
        """Events this sink lost: pushed out of its full queue, or still queued when close() gave up."""
        return (self._sub.dropped if self._sub is not None else 0) + self.discarded_on_close

    @property
    def queued(self) -> int:
        return len(self._sub) if self._sub is not None else 0

    def stats(self) -> dict[str, int]:
        """Counters for /metrics and the session report."""
        sub = self._sub.stats() if self._sub is not None else {"enqueued": 0, "taken": 0, "queued": 0}
        return {
            "enqueued": sub["enqueued"],
            "taken": sub["taken"],
            "queued": sub["queued"],
            "dropped": self.dropped,
            "events_logged": self.events_logged,
            "batches": self.batches,
            "errors": self.errors,
            "sessions_skipped": self.sessions_skipped,
        }

    def request_stop(self, *, now: bool = False) -> None:
        """Ask the worker to drain and finish (``now``: without waiting for queued events)."""
        if now:
            self._stop_deadline = time.monotonic()
        self._stop.set()

    def child_config(self) -> dict[str, Any]:
        """The constructor arguments of the child process's thread-mode sink (picklable)."""
        return {
            "outputs": self.outputs, "app_id": self.app_id, "recording_id": self.recording_id,
            "queue_size": self.queue_size, "max_batch": self.max_batch, "contract": self.contract,
            "joint_names": self.joint_names, "memory_limit": self.memory_limit,
            "max_active_sessions": self.max_active_sessions, "batch_interval_s": self.batch_interval_s,
            "worker_delay_s": self.worker_delay_s, "grpc_port": self._grpc_port, "spawn_url": self._spawn_url,
        }

    def worker_stats(self) -> dict[str, int]:
        """The worker's counters (what the child process reports to the parent)."""
        return {"events_logged": self.events_logged, "batches": self.batches, "errors": self.errors,
                "sessions_skipped": self.sessions_skipped}

    # ------------------------------------------------------------------ worker
    def _run(self, on_ready: Callable[[BaseException | None], None] | None = None) -> None:
        try:
            self._open_recording()
        except BaseException as exc:  # noqa: BLE001 (any start-up failure is reported by start())
            self._startup_error = exc
            self._ready.set()
            if on_ready is not None:
                on_ready(exc)
            return
        self._ready.set()
        if on_ready is not None:
            on_ready(None)
        sub = self._sub
        assert sub is not None  # set by start() before the thread exists
        try:
            while True:
                batch = sub.get_batch(self.max_batch, timeout=0.1)
                if batch:
                    t0 = time.monotonic()
                    self._process(batch)
                    # Coalesce: let events pile up for a while so each entity gets one larger
                    # send_columns per batch; the sleep also leaves the GIL/CPU to the relay. Most
                    # of a batch's cost is per entity, not per event, so a busy sink (many
                    # sessions) stretches its interval: at most a third of the time is spent working.
                    busy = time.monotonic() - t0
                    self._stop.wait(max(self.batch_interval_s - busy, 2.0 * busy))
                if self._stop.is_set():
                    if not batch and len(sub) == 0:
                        break
                    if time.monotonic() > self._stop_deadline:
                        self.discarded_on_close += len(sub.get_batch(self.queue_size, timeout=0))
                        break
        finally:
            self._finish()

    def _open_recording(self) -> None:
        self._writer.rec = open_recording(self.app_id, self.recording_id, self.outputs, grpc_port=self._grpc_port,
                                          spawn_url=self._spawn_url, memory_limit=self.memory_limit)

    def _finish(self) -> None:
        rec = self._writer.rec
        if rec is None:
            return
        try:
            self._translator.send_pending()
            self._translator.maybe_send_blueprint(force=True)  # the last layout, however recent the previous
            rec.flush(timeout_sec=2.0)
        except Exception as exc:  # noqa: BLE001 (a dead viewer: flush times out; the file sinks are complete)
            log.warning("Rerun sink: flush incomplete at close: %s", exc)
        try:
            rec.disconnect()  # finalises .rrd files, shuts the gRPC server down
        except Exception as exc:  # noqa: BLE001 (close must finish; the failure is logged)
            log.warning("Rerun sink: disconnect failed: %s", exc)
        self._writer.rec = None

    def _process(self, batch: list[Event]) -> None:
        for ev in batch:
            if self.worker_delay_s > 0:
                time.sleep(self.worker_delay_s)
            try:
                self._translator.handle(ev)
                self.events_logged += 1
            except Exception:
                self.errors += 1
                if self.errors <= 5 or self.errors % 1000 == 0:
                    log.exception("Rerun sink: could not log %s event of session %s", ev.kind, ev.session_id)
        self.sessions_skipped = self._translator.sessions_skipped
        try:
            self._translator.send_pending()
            self._translator.maybe_send_blueprint()
        except Exception:
            self.errors += 1
            if self.errors <= 5 or self.errors % 1000 == 0:
                log.exception("Rerun sink: send failed")
        self.batches += 1
        if self._on_batch is not None:
            self._on_batch()


__all__ = ["RerunSink"]
