"""RerunSink: the live dashboard, a bounded, drop-oldest subscriber of the proxy's EventBus.

Threading rule (anchors.md §6 #18: a Rerun SDK that blocked the caller stalled a control loop):
the relay only ever calls ``EventBus.publish``, which appends to this sink's bounded deque and never
blocks. **Every** Rerun SDK call (creating the recording, sinks, blueprints, ``send_columns``,
flush, disconnect) happens on the sink's own worker thread, on a dedicated ``rr.RecordingStream``
(never the global one, so several sinks and tests coexist). A slow, stalled or absent viewer
therefore only backs up this sink's queue, whose oldest events are dropped and counted
(``RerunSink.dropped``).

Isolation (``isolation=``): by default that worker runs in a **child process** (spawned), fed by a
forwarding thread that pickles batches from the bus subscription into a pipe. Measured with
bench/dashboard.py, the in-process worker's Python/SDK work (~20 ms per batch for an ALOHA-sized
session) held the proxy's GIL long enough to add ~35-50 % to the median round trip; the child
process removes that. A full pipe blocks only the forwarding thread, so the subscription still
drops-oldest and counts. ``isolation="thread"`` keeps everything in-process (used inside the child,
and automatically in daemonic processes, which multiprocessing forbids to have children).

Batching (see ``layout.py`` for the entity tree and budget): the worker takes up to ``max_batch``
events at a time and sends every entity's rows of the whole batch in **one** ``send_columns`` call.

Contract bounds are not part of any event yet; the sink takes them, in this order, from
``session_start``/``chunk`` payload key ``contract_bounds`` (``{"lower": [...], "upper": [...],
"joint_names": [...]}``), from ``contract_resolver(name, version)``, or from the ``contract`` given
to the constructor (not used for monitor-only sessions). Without any, the bound series are NaN.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import pickle
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from safecontract.dashboard import layout as L
from safecontract.dashboard.outputs import (
    LOOPBACK,
    OutputSpec,
    ViewerProcess,
    free_port,
    grpc_url,
    spawn_viewer_command,
    wait_http,
    wait_port,
    web_viewer_command,
    web_viewer_url,
)
from safecontract.proxy.service.events import Event, EventBus, Subscription

if TYPE_CHECKING:
    import rerun as rr

    from safecontract.dashboard.blueprint import SessionView
    from safecontract.proxy.contract import Contract

log = logging.getLogger("safecontract.dashboard")

#: Tabs kept in the blueprint (the newest sessions).
MAX_BLUEPRINT_TABS = 8

_LEVEL_INFO, _LEVEL_WARN, _LEVEL_ERROR = "INFO", "WARN", "ERROR"
_COLORS = {"raw": (150, 150, 150), "enforced": (31, 119, 180), "lower": (214, 39, 40), "upper": (214, 39, 40)}
_LANE_COLORS = {"episode": (44, 160, 44), "hold": (255, 127, 14), "fault": (214, 39, 40), "alarm": (148, 103, 189)}
_KIND_COLORS = [(214, 39, 40), (255, 127, 14), (188, 189, 34), (227, 119, 194), (140, 86, 75), (23, 190, 207), (127, 127, 127)]


def _num(x: Any) -> float:
    """A float for plotting: None / non-numeric / non-finite become NaN."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def _finite_or_nan(a: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, np.nan)


@dataclass
class _Rows:
    """Rows of one entity collected during a batch (sent with one send_columns call)."""

    kind: str  # "scalars" | "text"
    steps: list[np.ndarray] = field(default_factory=list)
    chunks: list[np.ndarray] = field(default_factory=list)
    walls: list[np.ndarray] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    levels: list[str] = field(default_factory=list)


@dataclass
class _ChunkBuffer:
    """A session's chunk data collected during one batch, kept columnar (flushed per entity)."""

    steps: list[np.ndarray] = field(default_factory=list)  # executed global steps, per chunk
    ks: list[int] = field(default_factory=list)
    chunk_ids: list[int] = field(default_factory=list)
    walls: list[float] = field(default_factory=list)
    last_steps: list[int] = field(default_factory=list)
    raw: list[np.ndarray] = field(default_factory=list)  # (k, D) per chunk
    enforced: list[np.ndarray] = field(default_factory=list)
    monitors: list[dict[str, Any]] = field(default_factory=list)
    cusum: list[tuple[float, float]] = field(default_factory=list)
    timing: list[tuple[float, float, float]] = field(default_factory=list)
    pv_steps: list[np.ndarray] = field(default_factory=list)
    pv_chunks: list[np.ndarray] = field(default_factory=list)
    pv_walls: list[np.ndarray] = field(default_factory=list)
    pv_values: list[np.ndarray] = field(default_factory=list)


@dataclass
class _Session:
    """Per-session bookkeeping of the worker (global step/chunk mapping across episode resets)."""

    sid: str
    paths: L.Paths
    contract: str | None = None
    contract_version: int | None = None
    monitor_only: bool = False
    mode: str | None = None
    episode: int = 0
    step_base: int = 0  # global step of the current episode's step 0
    chunk_base: int = 0  # global chunk of the current episode's chunk 0
    next_step: int = 0  # global step after the last executed step seen
    last_chunk: int | None = None  # the guard's (episode-relative) index of the last chunk seen
    last_g_chunk: int = -1
    last_g_start: int = 0
    last_k: int = 0  # executed steps of the last chunk
    dim: int | None = None
    names: list[str] = field(default_factory=list)
    groups: list[list[int]] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    bounds_payload: dict[str, Any] | None = None
    monitors: list[str] = field(default_factory=list)
    has_camera: bool = False
    last_image_wall: float = -math.inf
    buf: _ChunkBuffer = field(default_factory=_ChunkBuffer)

    def cursor(self) -> tuple[int, int]:
        """(step, chunk) for an event that belongs between chunks."""
        return self.next_step, self.last_g_chunk + 1

    def new_episode(self, episode: int | None) -> None:
        self.step_base = self.next_step
        self.chunk_base = self.last_g_chunk + 1
        self.last_chunk = None
        self.episode = self.episode + 1 if episode is None else int(episode)


class RerunSink:
    """Live Rerun dashboard of an EventBus. ``start()`` it (or use ``with``), ``close()`` it.

    bus: the proxy's EventBus. outputs: OutputSpecs (or spec strings, e.g. ``"save run.rrd"``).
    queue_size: this sink's bounded queue (drop-oldest). max_batch: events per worker batch.
    contract / contract_resolver: where contract bounds come from (module docstring).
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

        self._sub: Subscription | _PipeSource | None = None
        self._thread: threading.Thread | None = None
        self._child: Any = None  # multiprocessing.Process (isolation="process")
        self._conn: Any = None  # parent end of the pipe to the child
        self._on_batch: Callable[[], None] | None = None  # child: report counters to the parent
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._startup_error: BaseException | None = None
        self._procs: list[ViewerProcess] = []
        self._closed = False
        self._spawn_url: str | None = None
        self._stop_deadline = math.inf

        # Worker-thread state (never touched by other threads once started).
        self._rec: rr.RecordingStream | None = None
        self._sessions: dict[str, _Session] = {}
        self._skipped: OrderedDict[str, None] = OrderedDict()
        self._views: OrderedDict[str, SessionView] = OrderedDict()
        self._blueprint_sig: tuple[Any, ...] | None = None
        self._rows: dict[str, _Rows] = {}
        self._ended: list[_Session] = []
        self._styled: set[str] = set()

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
                self._start_child()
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
        if self._sub is not None:
            self._sub.close()  # unsubscribe: the relay's later events no longer reach this queue
        self._stop_deadline = time.monotonic() + min(3.0, timeout_s / 4)
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("Rerun sink worker did not stop within %.1f s; abandoning it (outputs may be incomplete)", timeout_s)
        if self._child is not None:
            self._stop_child(deadline)
        for proc in self._procs:
            proc.stop()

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

    # ------------------------------------------------------------------ process isolation
    def _child_config(self) -> dict[str, Any]:
        return {
            "outputs": self.outputs, "app_id": self.app_id, "recording_id": self.recording_id,
            "queue_size": self.queue_size, "max_batch": self.max_batch, "contract": self.contract,
            "joint_names": self.joint_names, "memory_limit": self.memory_limit,
            "max_active_sessions": self.max_active_sessions, "batch_interval_s": self.batch_interval_s,
            "worker_delay_s": self.worker_delay_s, "grpc_port": self._grpc_port, "spawn_url": self._spawn_url,
        }

    def _start_child(self) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that runs threads and an event loop
        self._conn, child_conn = ctx.Pipe(duplex=True)
        self._child = ctx.Process(target=_child_main, args=(child_conn, self._child_config()), name="rerun-sink", daemon=True)
        self._child.start()
        child_conn.close()
        if not self._conn.poll(self.startup_timeout_s):
            raise RuntimeError(f"Rerun sink process did not start within {self.startup_timeout_s:g} s")
        kind, error = self._conn.recv()
        if kind != "ready" or error is not None:
            self._startup_error = RuntimeError(str(error))
            return
        self._thread = threading.Thread(target=self._forward, name="rerun-sink-forward", daemon=True)
        self._thread.start()

    def _with_bounds(self, ev: Event) -> Event:
        """session_start with ``contract_bounds`` from the resolver (runs here: it may use the store)."""
        p = ev.payload
        if ev.kind != "session_start" or self.contract_resolver is None or "contract_bounds" in p or p.get("monitor_only"):
            return ev
        try:
            c = self.contract_resolver(p.get("contract"), p.get("contract_version"))
        except Exception:
            log.exception("Rerun sink: contract_resolver failed for %s", p.get("contract"))
            return ev
        if c is None:
            return ev
        bounds = {"lower": c.lower.tolist(), "upper": c.upper.tolist(),
                  "joint_names": list(c.joint_names) if c.joint_names else None}
        # A new payload dict: published payloads are shared and must never be mutated.
        return Event(ev.seq, ev.kind, ev.session_id, ev.time, {**p, "contract_bounds": bounds})

    def _forward(self) -> None:
        """Parent side: bus subscription -> pickled batches -> pipe. Blocks only itself."""
        sub = self._sub
        assert sub is not None
        while True:
            batch = sub.get_batch(self.max_batch, timeout=0.1)
            if batch:
                batch = [self._with_bounds(ev) for ev in batch]
                try:
                    data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                except Exception:
                    self.errors += len(batch)
                    log.exception("Rerun sink: could not pickle a batch of %d events", len(batch))
                    continue
                try:
                    self._conn.send_bytes(data)
                except (OSError, EOFError, ValueError):
                    log.error("Rerun sink process is gone; the dashboard stops (events are now dropped)")
                    return
            self._poll_child()
            if self._stop.is_set():
                if not batch and len(sub) == 0:
                    break
                if time.monotonic() > self._stop_deadline:
                    self.discarded_on_close += len(sub.get_batch(self.queue_size, timeout=0))
                    break
            elif batch:
                self._stop.wait(min(self.batch_interval_s, 0.05))  # fewer, larger pipe writes
        try:
            self._conn.send_bytes(b"")  # end of stream: the child drains, finalises, reports
        except (OSError, EOFError, ValueError):
            pass

    def _poll_child(self) -> bool:
        """Read the child's counter reports; True once its final report arrived."""
        final = False
        try:
            while self._conn.poll(0):
                kind, stats = self._conn.recv()
                self.events_logged, self.batches = stats["events_logged"], stats["batches"]
                self.errors = max(self.errors, stats["errors"])
                self.sessions_skipped = stats["sessions_skipped"]
                final = final or kind == "final"
        except (OSError, EOFError):
            return True
        return final

    def _stop_child(self, deadline: float) -> None:
        done = False
        while not done and time.monotonic() < deadline and self._child.is_alive():
            done = self._poll_child()
            if not done:
                self._conn.poll(0.05)
        self._poll_child()
        self._child.join(max(0.0, deadline - time.monotonic()))
        if self._child.is_alive():
            log.error("Rerun sink process did not finish in time; killing it (outputs may be incomplete)")
            self._child.kill()
            self._child.join(5)
        self._conn.close()

    def _worker_stats(self) -> dict[str, int]:
        return {"events_logged": self.events_logged, "batches": self.batches, "errors": self.errors,
                "sessions_skipped": self.sessions_skipped}

    # ------------------------------------------------------------------ worker
    def _run(self, on_ready: Callable[[BaseException | None], None] | None = None) -> None:
        try:
            self._open_recording()
        except BaseException as exc:  # reported by start()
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
        import rerun as rr

        from safecontract.dashboard.blueprint import build_blueprint

        rec = rr.RecordingStream(self.app_id, recording_id=self.recording_id, make_default=False, make_thread_default=False)
        sinks: list[Any] = []
        for o in self.outputs:
            if o.kind == "web":
                assert self._grpc_port is not None
                sinks.append(rr.GrpcServerSink(LOOPBACK, self._grpc_port, server_memory_limit=self.memory_limit))
            elif o.kind == "spawn":
                sinks.append(rr.GrpcSink(self._spawn_url))
            elif o.kind == "connect":
                sinks.append(rr.GrpcSink(o.arg))
            elif o.kind == "save":
                assert o.arg is not None
                Path(o.arg).parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(o.arg))
        rec.set_sinks(*sinks)
        self._rec = rec
        rec.send_blueprint(build_blueprint([]), make_active=True, make_default=True)

    def _finish(self) -> None:
        rec = self._rec
        if rec is None:
            return
        try:
            self._send_rows()
            rec.flush(timeout_sec=2.0)
        except Exception as exc:  # a dead viewer: flush times out; the file sinks are still complete
            log.warning("Rerun sink: flush incomplete at close: %s", exc)
        try:
            rec.disconnect()  # finalises .rrd files, shuts the gRPC server down
        except Exception as exc:
            log.warning("Rerun sink: disconnect failed: %s", exc)
        self._rec = None

    def _process(self, batch: list[Event]) -> None:
        for ev in batch:
            if self.worker_delay_s > 0:
                time.sleep(self.worker_delay_s)
            try:
                self._handle(ev)
                self.events_logged += 1
            except Exception:
                self.errors += 1
                if self.errors <= 5 or self.errors % 1000 == 0:
                    log.exception("Rerun sink: could not log %s event of session %s", ev.kind, ev.session_id)
        try:
            self._send_rows()
            self._maybe_send_blueprint()
        except Exception:
            self.errors += 1
            if self.errors <= 5 or self.errors % 1000 == 0:
                log.exception("Rerun sink: send failed")
        self.batches += 1
        if self._on_batch is not None:
            self._on_batch()

    # ------------------------------------------------------------------ row accumulation
    def _add(
        self,
        entity: str,
        steps: np.ndarray | int,
        chunks: np.ndarray | int,
        wall: float,
        values: np.ndarray,
    ) -> None:
        steps_a = np.atleast_1d(np.asarray(steps, dtype=np.int64))
        n = steps_a.shape[0]
        rows = self._rows.setdefault(entity, _Rows("scalars"))
        rows.steps.append(steps_a)
        rows.chunks.append(np.broadcast_to(np.asarray(chunks, dtype=np.int64), (n,)))
        rows.walls.append(np.full(n, wall))
        rows.values.append(np.asarray(values, dtype=np.float64).reshape(n, -1))

    def _text(self, st: _Session, step: int, chunk: int, wall: float, level: str, text: str) -> None:
        rows = self._rows.setdefault(st.paths.log, _Rows("text"))
        rows.steps.append(np.array([step], dtype=np.int64))
        rows.chunks.append(np.array([chunk], dtype=np.int64))
        rows.walls.append(np.array([wall]))
        rows.values.append(text)
        rows.levels.append(level)

    def _send_rows(self) -> None:
        import rerun as rr

        rec = self._rec
        rows_by_entity, self._rows = self._rows, {}
        if rec is None:
            return
        for st in list(self._sessions.values()) + self._ended:
            self._send_chunks(st)
        self._ended = []
        for entity, rows in rows_by_entity.items():
            indexes = [
                rr.TimeColumn(L.TIMELINE_STEP, sequence=np.concatenate(rows.steps)),
                rr.TimeColumn(L.TIMELINE_CHUNK, sequence=np.concatenate(rows.chunks)),
                rr.TimeColumn(L.TIMELINE_WALL, timestamp=np.concatenate(rows.walls)),
            ]
            if rows.kind == "text":
                self._send(entity, indexes, rr.TextLog.columns(text=rows.values, level=rows.levels))
                continue
            values = np.concatenate(rows.values, axis=0)
            scalars = values[:, 0] if values.shape[1] == 1 else values
            self._send(entity, indexes, rr.Scalars.columns(scalars=scalars))

    def _send(self, entity: str, indexes: list[Any], columns: Any) -> None:
        """send_columns, after yielding the GIL: the relay's event loop (same process) then waits
        for at most one send (~0.3 ms) instead of CPython's 5 ms switch interval."""
        time.sleep(0)
        assert self._rec is not None
        self._rec.send_columns(entity, indexes=indexes, columns=columns)

    def _indexes(self, steps: np.ndarray, chunks: np.ndarray, walls: np.ndarray) -> list[Any]:
        import rerun as rr


        return [
            rr.TimeColumn(L.TIMELINE_STEP, sequence=steps),
            rr.TimeColumn(L.TIMELINE_CHUNK, sequence=chunks),
            rr.TimeColumn(L.TIMELINE_WALL, timestamp=walls),
        ]

    def _send_chunks(self, st: _Session) -> None:
        """One send_columns per entity for all chunks of the batch (actions, monitors, detector)."""
        import rerun as rr

        b, st.buf = st.buf, _ChunkBuffer()
        rec = self._rec
        if not b.ks or rec is None:
            return
        n = int(sum(b.ks))
        if n > 0 and st.lower is not None and st.upper is not None:
            idx = self._indexes(np.concatenate(b.steps), np.repeat(np.asarray(b.chunk_ids, dtype=np.int64), b.ks),
                                np.repeat(np.asarray(b.walls), b.ks))
            raw, enf = np.concatenate(b.raw), np.concatenate(b.enforced)
            for group, label in zip(st.groups, st.labels, strict=True):
                cols: list[np.ndarray] = []
                for j in group:
                    cols += [raw[:, j], enf[:, j], np.full(n, st.lower[j]), np.full(n, st.upper[j])]
                self._send(st.paths.action(label), idx, rr.Scalars.columns(scalars=np.column_stack(cols)))
        idx = self._indexes(np.asarray(b.last_steps, dtype=np.int64), np.asarray(b.chunk_ids, dtype=np.int64), np.asarray(b.walls))
        for name in st.monitors:
            values = np.array([_num(m.get(name)) for m in b.monitors])
            if np.isnan(values).all() and not any(name in m for m in b.monitors):
                continue
            entity = st.paths.monitor(name)
            self._style(entity, lambda name=name: rr.SeriesLines(names=[name]))
            self._send(entity, idx, rr.Scalars.columns(scalars=values))
        self._style(st.paths.cusum, lambda: rr.SeriesLines(names=list(L.CUSUM_SERIES), colors=[(31, 119, 180), (214, 39, 40)]))
        self._send(st.paths.cusum, idx, rr.Scalars.columns(scalars=np.asarray(b.cusum, dtype=np.float64)))
        self._style(st.paths.timing, lambda: rr.SeriesLines(names=list(L.TIMING_SERIES)))
        self._send(st.paths.timing, idx, rr.Scalars.columns(scalars=np.asarray(b.timing, dtype=np.float64)))
        if b.pv_values:
            self._style(st.paths.p_value, lambda: rr.SeriesPoints(names=["p-value"], markers=["circle"], marker_sizes=[1.5]))
            idx = self._indexes(np.concatenate(b.pv_steps), np.concatenate(b.pv_chunks), np.concatenate(b.pv_walls))
            self._send(st.paths.p_value, idx, rr.Scalars.columns(scalars=np.concatenate(b.pv_values)))

    def _style(self, entity: str, make: Callable[[], Any]) -> None:
        """Log an entity's static styling once (``make`` builds the archetype only then)."""
        if entity in self._styled or self._rec is None:
            return
        self._styled.add(entity)
        self._rec.log(entity, make(), static=True)

    # ------------------------------------------------------------------ sessions
    def _session(self, ev: Event) -> _Session | None:
        st = self._sessions.get(ev.session_id)
        if st is not None:
            return st
        if ev.session_id in self._skipped:
            return None
        if len(self._sessions) >= self.max_active_sessions:
            self.sessions_skipped += 1
            self._skipped[ev.session_id] = None
            while len(self._skipped) > 4096:
                self._skipped.popitem(last=False)
            log.warning("Rerun sink: %d sessions already shown; not logging session %s", len(self._sessions), ev.session_id)
            return None
        st = _Session(ev.session_id, L.Paths(ev.session_id))
        self._sessions[ev.session_id] = st
        return st

    def _resolve_bounds(self, st: _Session, dim: int) -> None:
        """Joint names and bounds of a session whose action dimension just became known."""
        lower = upper = None
        names: list[str] | None = None
        src = st.bounds_payload
        if src:
            lower, upper = src.get("lower"), src.get("upper")
            names = src.get("joint_names")
        if lower is None and not st.monitor_only:
            contract = None
            if self.contract_resolver is not None and st.contract is not None:
                contract = self.contract_resolver(st.contract, st.contract_version)
            if contract is None:
                contract = self.contract
            if contract is not None:
                lower, upper = contract.lower, contract.upper
                names = names or (list(contract.joint_names) if contract.joint_names else None)
        names = names or self.joint_names
        st.names = list(names) if names is not None and len(names) == dim else L.default_joint_names(dim)

        def vec(x: Any) -> np.ndarray:
            if x is None:
                return np.full(dim, np.nan)
            a = np.asarray([_num(v) for v in np.ravel(np.asarray(x, dtype=object))], dtype=np.float64)
            return a if a.shape == (dim,) else np.full(dim, np.nan)

        st.lower, st.upper = vec(lower), vec(upper)
        st.dim = dim
        st.groups = L.joint_groups(dim)
        st.labels = [L.group_label(g, st.names) for g in st.groups]
        if len(set(st.labels)) != len(st.labels):  # duplicate joint names: fall back to indices
            st.names = L.default_joint_names(dim)
            st.labels = [L.group_label(g, st.names) for g in st.groups]
        import rerun as rr

        for group, label in zip(st.groups, st.labels, strict=True):
            series = [f"{st.names[j]} {s}" if len(group) > 1 else s for j in group for s in L.ACTION_SERIES]
            colors = [_COLORS[s] for _ in group for s in L.ACTION_SERIES]
            widths = [1.0, 2.0, 1.0, 1.0] * len(group)
            self._style(st.paths.action(label), lambda s=series, c=colors, w=widths: rr.SeriesLines(names=s, colors=c, widths=w))

    # ------------------------------------------------------------------ event handlers
    def _handle(self, ev: Event) -> None:
        st = self._session(ev)
        if st is None:
            return
        handler = getattr(self, f"_on_{ev.kind}", None)
        if handler is not None:
            handler(st, ev, ev.payload)
        if ev.kind == "session_end":
            self._ended.append(self._sessions.pop(ev.session_id))  # its buffered rows go out with this batch

    def _lane(self, st: _Session, lane: str, step: int, chunk: int, wall: float) -> None:
        import rerun as rr

        entity = st.paths.event(lane)
        self._style(entity, lambda: rr.SeriesPoints(names=[lane], colors=[_LANE_COLORS[lane]], markers=["diamond"], marker_sizes=[5.0]))
        self._add(entity, step, chunk, wall, np.array([L.EVENT_LANES[lane]]))

    def _on_session_start(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        st.contract = p.get("contract")
        st.contract_version = p.get("contract_version")
        st.monitor_only = bool(p.get("monitor_only"))
        st.mode = p.get("mode")
        if isinstance(p.get("contract_bounds"), dict):
            st.bounds_payload = p["contract_bounds"]
        step, chunk = st.cursor()
        contract = f"{st.contract} v{st.contract_version}" if st.contract else "none (monitor-only)"
        self._text(
            st, step, chunk, ev.time, _LEVEL_INFO,
            f"session {st.sid} start: contract={contract} mode={st.mode} exec_steps={p.get('exec_steps')} "
            f"upstream={p.get('upstream')} peer={p.get('peer')}",
        )
        if st.monitor_only:
            self._text(st, step, chunk, ev.time, _LEVEL_WARN, "monitor-only: actions are NOT bounded or rate-limited")
        self._lane(st, "episode", step, chunk, ev.time)

    def _on_chunk(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        rep: dict[str, Any] = p.get("report") or {}
        enforced = np.asarray(p["enforced"], dtype=np.float64)
        if enforced.ndim != 2 or enforced.shape[1] < 1:
            raise ValueError(f"chunk event with enforced actions of shape {enforced.shape}, expected (H, D)")
        horizon, dim = enforced.shape
        if st.bounds_payload is None and isinstance(p.get("contract_bounds"), dict):
            st.bounds_payload = p["contract_bounds"]
            st.dim = None
        if st.dim != dim:
            if st.buf.ks:
                self._send_chunks(st)  # rows of the old width must not be stacked with the new
            self._resolve_bounds(st, dim)
        idx = int(rep.get("chunk", p.get("chunk", 0)))
        if st.last_chunk is not None and idx <= st.last_chunk:
            # The guard restarted its chunk counter without a `reset` event: an in-band episode start.
            st.new_episode(None)
            self._text(st, st.next_step, st.last_g_chunk + 1, ev.time, _LEVEL_INFO, f"episode {st.episode} start (in-band reset)")
            self._lane(st, "episode", st.next_step, st.last_g_chunk + 1, ev.time)
        k = int(rep.get("executed_steps") or horizon)
        k = max(0, min(k, horizon))
        g_chunk = st.chunk_base + idx
        g_start = st.step_base + int(rep.get("step_start", st.next_step - st.step_base))
        st.last_chunk, st.last_g_chunk, st.last_g_start, st.last_k = idx, g_chunk, g_start, k
        st.next_step = max(st.next_step, g_start + k)
        last_step = g_start + max(k - 1, 0)
        wall = ev.time

        b = st.buf
        b.steps.append(g_start + np.arange(k, dtype=np.int64))
        b.ks.append(k)
        b.chunk_ids.append(g_chunk)
        b.walls.append(wall)
        b.last_steps.append(last_step)
        b.enforced.append(_finite_or_nan(enforced[:k]))
        b.raw.append(_raw_array(p.get("raw"), enforced.shape)[:k])
        monitors = rep.get("monitors") or {}
        for name in monitors:
            if name not in st.monitors and len(st.monitors) < L.MAX_MONITOR_ENTITIES:
                st.monitors.append(name)
        b.monitors.append(monitors)
        det = rep.get("detector") or {}
        b.cusum.append((_num(det.get("statistic")), _num(det.get("threshold"))))
        timing = p.get("proxy_timing") or {}
        b.timing.append(tuple(_num(timing.get(name)) for name in L.TIMING_SERIES))  # type: ignore[arg-type]
        p_values = rep.get("p_values") or []
        if p_values:
            n = min(len(p_values), max(k, 1))
            b.pv_steps.append(g_start + np.arange(n, dtype=np.int64))
            b.pv_chunks.append(np.full(n, g_chunk, dtype=np.int64))
            b.pv_walls.append(np.full(n, wall))
            b.pv_values.append(np.array(p_values[:n], dtype=np.float64))  # None -> nan

        image = p.get("image")
        if isinstance(image, np.ndarray) and image.ndim in (2, 3) and wall - st.last_image_wall >= 1.0 / L.IMAGE_MAX_HZ:
            st.last_image_wall = wall
            st.has_camera = True
            rec = self._rec
            assert rec is not None
            rec.set_time(L.TIMELINE_STEP, sequence=last_step)
            rec.set_time(L.TIMELINE_CHUNK, sequence=g_chunk)
            rec.set_time(L.TIMELINE_WALL, timestamp=wall)
            rec.log(st.paths.camera, rr.Image(image))

        self._update_view(st)

    def _on_violation(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        listed = p.get("violations") or []
        for v in listed:
            kind = str(v.get("kind", "unknown"))
            joint = int(v.get("joint", -1))
            step = st.step_base + int(v.get("step", st.next_step - st.step_base))
            chunk = st.chunk_base + int(v.get("chunk", p.get("chunk", 0)))
            entity = st.paths.violation(kind)
            color = _KIND_COLORS[_KINDS.index(kind)] if kind in _KINDS else (127, 127, 127)
            self._style(entity, lambda kind=kind, color=color: rr.SeriesPoints(names=[kind], colors=[color], markers=["cross"], marker_sizes=[4.0]))
            self._add(entity, step, chunk, ev.time, np.array([float(joint)]))
            name = st.names[joint] if 0 <= joint < len(st.names) else ("all" if joint < 0 else str(joint))
            index = int(v.get("index", 0))
            # The guard checks all H raw steps; only the first K reach the robot.
            proposed = " (proposed, not executed)" if index >= st.last_k else ""
            self._text(
                st, step, chunk, ev.time, _LEVEL_WARN,
                f"violation {kind}: joint {name} ({joint}) value={_num(v.get('value')):.6g} "
                f"limit={_num(v.get('limit')):.6g} magnitude={_num(v.get('magnitude')):.3g} "
                f"(chunk {v.get('chunk')}, step {v.get('step')}, episode {st.episode}){proposed}",
            )
        total = int(p.get("total", len(listed)))
        if total > len(listed):
            step, chunk = st.step_base + int(p.get("step_start", 0)), st.chunk_base + int(p.get("chunk", 0))
            counts = ", ".join(f"{k}={n}" for k, n in sorted((p.get("counts") or {}).items()))
            self._text(st, step, chunk, ev.time, _LEVEL_WARN, f"{total - len(listed)} more violations in chunk {p.get('chunk')} not listed ({counts})")

    def _chunk_pos(self, st: _Session, chunk: Any) -> tuple[int, int]:
        """(step, chunk) of the guard's chunk index ``chunk`` if it is the last one seen, else the cursor."""
        if chunk is not None and st.last_chunk is not None and int(chunk) == st.last_chunk:
            return st.last_g_start, st.last_g_chunk
        return st.cursor()

    def _on_hold(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        step, chunk = self._chunk_pos(st, p.get("chunk"))
        self._lane(st, "hold", step, chunk, ev.time)
        self._text(st, step, chunk, ev.time, _LEVEL_ERROR, f"HOLD ({p.get('source')}): {p.get('reason')}")

    def _on_fault(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        step, chunk = st.cursor()
        self._lane(st, "fault", step, chunk, ev.time)
        self._text(
            st, step, chunk, ev.time, _LEVEL_ERROR,
            f"FAULT {p.get('kind')}: {p.get('message')} (upstream {p.get('upstream')}); latched until reset",
        )

    def _on_alarm(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        if p.get("source") == "fault":
            step, chunk = st.cursor()
        else:
            step, chunk = self._chunk_pos(st, p.get("chunk"))
        self._lane(st, "alarm", step, chunk, ev.time)
        det = p.get("detector") or {}
        detail = ""
        if det:
            statistic = _num(det.get("statistic"))
            detail = f" statistic={statistic:.4g} threshold={_num(det.get('threshold')):.4g} n_alarms={det.get('n_alarms')}"
            self._style(st.paths.alarm_marker, lambda: rr.SeriesPoints(names=["alarm"], colors=[_LANE_COLORS["alarm"]], markers=["asterisk"], marker_sizes=[6.0]))
            self._add(st.paths.alarm_marker, step, chunk, ev.time, np.array([statistic]))
        self._text(st, step, chunk, ev.time, _LEVEL_WARN, f"ALARM ({p.get('source')}): {p.get('message')}{detail}")

    def _on_reset(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        st.new_episode(p.get("episode"))
        step, chunk = st.cursor()
        cleared = p.get("cleared_fault")
        what = f"; cleared fault {cleared.get('kind')}" if isinstance(cleared, dict) else ""
        self._lane(st, "episode", step, chunk, ev.time)
        self._text(st, step, chunk, ev.time, _LEVEL_INFO, f"episode {st.episode} start (reset{what}; reconnected={p.get('reconnected')})")

    def _on_outcome(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        step, chunk = max(st.next_step - 1, 0), max(st.last_g_chunk, 0)
        success = bool(p.get("success"))
        coverage = _num(p.get("coverage"))
        self._style(st.paths.outcome, lambda: rr.SeriesPoints(names=list(L.OUTCOME_SERIES), markers=["square", "circle"], marker_sizes=[6.0, 6.0]))
        self._add(st.paths.outcome, step, chunk, ev.time, np.array([1.0 if success else 0.0, coverage]))
        self._text(
            st, step, chunk, ev.time, _LEVEL_INFO if success else _LEVEL_WARN,
            f"episode {p.get('episode', st.episode)} outcome: {'SUCCESS' if success else 'FAILURE'} "
            f"steps={p.get('steps')} coverage={coverage:.3f}",
        )

    def _on_session_end(self, st: _Session, ev: Event, p: dict[str, Any]) -> None:
        step, chunk = st.cursor()
        self._text(
            st, step, chunk, ev.time, _LEVEL_WARN if p.get("faulted") else _LEVEL_INFO,
            f"session end: {p.get('reason')}; chunks={p.get('chunks')} holds={p.get('holds')} "
            f"violations={p.get('violations')} alarms={p.get('alarms')} faulted={p.get('faulted')} "
            f"duration={_num(p.get('duration_s')):.1f}s",
        )

    # ------------------------------------------------------------------ blueprint
    def _update_view(self, st: _Session) -> None:
        from safecontract.dashboard.blueprint import SessionView

        view = self._views.get(st.sid)
        if view is None:
            title = f"{st.sid[:8]} · {st.contract or 'monitor-only'}"
            view = SessionView(st.sid, title)
            self._views[st.sid] = view
            while len(self._views) > MAX_BLUEPRINT_TABS:
                self._views.popitem(last=False)
        view.action_labels = list(st.labels)
        view.monitor_names = list(st.monitors)
        view.has_camera = st.has_camera

    def _maybe_send_blueprint(self) -> None:
        from safecontract.dashboard.blueprint import build_blueprint

        sig = tuple((v.session_id, tuple(v.action_labels), tuple(v.monitor_names), v.has_camera) for v in self._views.values())
        if sig == self._blueprint_sig or self._rec is None:
            return
        self._blueprint_sig = sig
        self._rec.send_blueprint(build_blueprint(list(self._views.values())), make_active=True, make_default=True)


_KINDS = ("bounds", "velocity", "acceleration", "jerk", "non_finite", "shape", "dtype")


def _raw_array(raw: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The raw chunk as float64 of ``shape`` (NaN where missing, non-numeric or non-finite)."""
    if raw is None:
        return np.full(shape, np.nan)
    try:
        a = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        return np.full(shape, np.nan)
    if a.shape != shape:
        return np.full(shape, np.nan)
    return _finite_or_nan(a)


class _PipeSource:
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
            self._sink._stop_deadline = time.monotonic()
            self._sink._stop.set()
            return []
        return pickle.loads(data)  # noqa: S301 (our own parent process, over a private pipe)

    def __len__(self) -> int:
        try:
            return 1 if self._conn.poll(0) else 0
        except (OSError, EOFError):
            return 0

    def stats(self) -> dict[str, int]:
        return {"queued": len(self), "enqueued": 0, "dropped": 0, "taken": 0, "maxsize": 0}


def _child_main(conn: Any, cfg: dict[str, Any]) -> None:
    """Entry point of the sink's child process: the thread-mode worker, fed by the pipe."""
    try:
        os.nice(10)  # on a busy machine the proxy must win the CPU; the dashboard may fall behind
    except (AttributeError, OSError):
        pass
    grpc_port, spawn_url = cfg.pop("grpc_port"), cfg.pop("spawn_url")
    sink = RerunSink(EventBus(), cfg.pop("outputs"), isolation="thread", **cfg)
    sink._grpc_port, sink._spawn_url = grpc_port, spawn_url
    sink._sub = _PipeSource(conn, sink)
    last = [0.0]

    def report() -> None:
        now = time.monotonic()
        if now - last[0] >= 0.5:
            last[0] = now
            conn.send(("stats", sink._worker_stats()))

    sink._on_batch = report
    sink._run(on_ready=lambda exc: conn.send(("ready", None if exc is None else f"{type(exc).__name__}: {exc}")))
    try:
        conn.send(("final", sink._worker_stats()))
    except (OSError, EOFError):
        pass
