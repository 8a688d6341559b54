"""Columnar batching of the dashboard's rows: one ``send_columns`` call per entity per worker batch.

The event translator (``translate.py``) appends rows here while it handles a batch of events; the
sink's worker then sends every entity's rows of the whole batch at once (``layout.py`` explains the
budget). Everything here runs on the sink's worker thread only (never on the relay's event loop).

* ``Rows``: an entity's scalar or text rows collected during a batch;
* ``ChunkBuffer`` / ``SessionState``: a session's chunk data of the batch, kept columnar, and the
  bookkeeping that maps the guard's episode-relative step/chunk indices onto session-global timelines;
* ``ColumnWriter``: owns the ``rr.RecordingStream``, collects rows and sends them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from safecontract.dashboard import layout as L

if TYPE_CHECKING:
    import rerun as rr


def num(x: Any) -> float:
    """A float for plotting: None / non-numeric / non-finite become NaN."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def finite_or_nan(a: np.ndarray) -> np.ndarray:
    """``a`` with every non-finite entry replaced by NaN (Rerun plots NaN as a gap)."""
    return np.where(np.isfinite(a), a, np.nan)


def raw_array(raw: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The raw chunk as float64 of ``shape`` (NaN where missing, non-numeric or non-finite)."""
    if raw is None:
        return np.full(shape, np.nan)
    try:
        a = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        return np.full(shape, np.nan)
    if a.shape != shape:
        return np.full(shape, np.nan)
    return finite_or_nan(a)


@dataclass
class Rows:
    """Rows of one entity collected during a batch (sent with one send_columns call)."""

    kind: str  # "scalars" | "text"
    steps: list[np.ndarray] = field(default_factory=list)
    chunks: list[np.ndarray] = field(default_factory=list)
    walls: list[np.ndarray] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    levels: list[str] = field(default_factory=list)


@dataclass
class ChunkBuffer:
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
class SessionState:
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
    has_state: bool = False
    last_image_wall: float = -math.inf
    buf: ChunkBuffer = field(default_factory=ChunkBuffer)

    def cursor(self) -> tuple[int, int]:
        """(step, chunk) for an event that belongs between chunks."""
        return self.next_step, self.last_g_chunk + 1

    def new_episode(self, episode: int | None) -> None:
        self.step_base = self.next_step
        self.chunk_base = self.last_g_chunk + 1
        self.last_chunk = None
        self.episode = self.episode + 1 if episode is None else int(episode)


class ColumnWriter:
    """Collects a batch's rows per entity and sends each entity's rows with one ``send_columns``.

    ``rec``: the worker's own ``rr.RecordingStream`` (None until the outputs are open; rows added
    meanwhile are dropped at the next send).
    """

    def __init__(self) -> None:
        self.rec: rr.RecordingStream | None = None
        self._rows: dict[str, Rows] = {}
        self._styled: set[str] = set()

    # ------------------------------------------------------------------ row accumulation
    def add(self, entity: str, steps: np.ndarray | int, chunks: np.ndarray | int, wall: float,
            values: np.ndarray) -> None:
        """Scalar rows: ``values`` (n,) or (n, S) at ``steps`` (n,) / ``chunks`` (broadcast) / ``wall``."""
        steps_a = np.atleast_1d(np.asarray(steps, dtype=np.int64))
        n = steps_a.shape[0]
        rows = self._rows.setdefault(entity, Rows("scalars"))
        rows.steps.append(steps_a)
        rows.chunks.append(np.broadcast_to(np.asarray(chunks, dtype=np.int64), (n,)))
        rows.walls.append(np.full(n, wall))
        rows.values.append(np.asarray(values, dtype=np.float64).reshape(n, -1))

    def text(self, entity: str, step: int, chunk: int, wall: float, level: str, text: str) -> None:
        """One TextLog row of ``entity`` at (step, chunk, wall)."""
        rows = self._rows.setdefault(entity, Rows("text"))
        rows.steps.append(np.array([step], dtype=np.int64))
        rows.chunks.append(np.array([chunk], dtype=np.int64))
        rows.walls.append(np.array([wall]))
        rows.values.append(text)
        rows.levels.append(level)

    def style(self, entity: str, make: Callable[[], Any]) -> None:
        """Log an entity's static styling once (``make`` builds the archetype only then)."""
        if entity in self._styled or self.rec is None:
            return
        self._styled.add(entity)
        self.rec.log(entity, make(), static=True)

    # ------------------------------------------------------------------ sending
    def take_rows(self) -> dict[str, Rows]:
        """The rows collected so far (the writer starts a new batch)."""
        rows, self._rows = self._rows, {}
        return rows

    def send_rows(self, rows_by_entity: dict[str, Rows]) -> None:
        """One send_columns per entity of ``rows_by_entity`` (from ``take_rows``)."""
        import rerun as rr

        for entity, rows in rows_by_entity.items():
            indexes = self.indexes(np.concatenate(rows.steps), np.concatenate(rows.chunks), np.concatenate(rows.walls))
            if rows.kind == "text":
                self.send(entity, indexes, rr.TextLog.columns(text=rows.values, level=rows.levels))
                continue
            values = np.concatenate(rows.values, axis=0)
            scalars = values[:, 0] if values.shape[1] == 1 else values
            self.send(entity, indexes, rr.Scalars.columns(scalars=scalars))

    def send(self, entity: str, indexes: list[Any], columns: Any) -> None:
        """send_columns, after yielding the GIL: the relay's event loop (same process) then waits
        for at most one send (~0.3 ms) instead of CPython's 5 ms switch interval."""
        time.sleep(0)
        assert self.rec is not None
        self.rec.send_columns(entity, indexes=indexes, columns=columns)

    @staticmethod
    def indexes(steps: np.ndarray, chunks: np.ndarray, walls: np.ndarray) -> list[Any]:
        """The three timeline columns (step, chunk, wall) of a send_columns call."""
        import rerun as rr

        return [
            rr.TimeColumn(L.TIMELINE_STEP, sequence=steps),
            rr.TimeColumn(L.TIMELINE_CHUNK, sequence=chunks),
            rr.TimeColumn(L.TIMELINE_WALL, timestamp=walls),
        ]

    def send_chunks(self, st: SessionState) -> None:
        """One send_columns per entity for all chunks of the batch (actions, monitors, detector)."""
        import rerun as rr

        b, st.buf = st.buf, ChunkBuffer()
        if not b.ks or self.rec is None:
            return
        n = int(sum(b.ks))
        if n > 0 and st.lower is not None and st.upper is not None:
            idx = self.indexes(np.concatenate(b.steps), np.repeat(np.asarray(b.chunk_ids, dtype=np.int64), b.ks),
                               np.repeat(np.asarray(b.walls), b.ks))
            raw, enf = np.concatenate(b.raw), np.concatenate(b.enforced)
            for group, label in zip(st.groups, st.labels, strict=True):
                cols: list[np.ndarray] = []
                for j in group:
                    cols += [raw[:, j], enf[:, j], np.full(n, st.lower[j]), np.full(n, st.upper[j])]
                self.send(st.paths.action(label), idx, rr.Scalars.columns(scalars=np.column_stack(cols)))
        idx = self.indexes(np.asarray(b.last_steps, dtype=np.int64), np.asarray(b.chunk_ids, dtype=np.int64),
                           np.asarray(b.walls))
        for name in st.monitors:
            values = np.array([num(m.get(name)) for m in b.monitors])
            if np.isnan(values).all() and not any(name in m for m in b.monitors):
                continue
            entity = st.paths.monitor(name)
            self.style(entity, lambda name=name: rr.SeriesLines(names=[name]))
            self.send(entity, idx, rr.Scalars.columns(scalars=values))
        self.style(st.paths.cusum,
                   lambda: rr.SeriesLines(names=list(L.CUSUM_SERIES), colors=[(31, 119, 180), (214, 39, 40)]))
        self.send(st.paths.cusum, idx, rr.Scalars.columns(scalars=np.asarray(b.cusum, dtype=np.float64)))
        self.style(st.paths.timing, lambda: rr.SeriesLines(names=list(L.TIMING_SERIES)))
        self.send(st.paths.timing, idx, rr.Scalars.columns(scalars=np.asarray(b.timing, dtype=np.float64)))
        if b.pv_values:
            self.style(st.paths.p_value,
                       lambda: rr.SeriesPoints(names=["p-value"], markers=["circle"], marker_sizes=[1.5]))
            idx = self.indexes(np.concatenate(b.pv_steps), np.concatenate(b.pv_chunks), np.concatenate(b.pv_walls))
            self.send(st.paths.p_value, idx, rr.Scalars.columns(scalars=np.concatenate(b.pv_values)))


__all__ = ["ChunkBuffer", "ColumnWriter", "Rows", "SessionState", "finite_or_nan", "num", "raw_array"]
