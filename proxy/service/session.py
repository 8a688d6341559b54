"""Per-connection session state and the registry behind ``GET /v1/sessions``.

A session is one robot connection (= one episode for our sim robots; ``POST
/v1/sessions/{id}/reset`` or an observation with ``"reset": True`` starts a new episode on the same
connection). ``Session`` is the state record; ``robot_session.GuardedSession`` acts on it. All state
is mutated only on the event loop; ``Session.lock`` serialises request handling against REST resets.
"""

from __future__ import annotations

import asyncio
import secrets
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.service.store import to_jsonable


def new_session_id() -> str:
    """16 hex chars from the OS CSPRNG (session ids appear in URLs; they must not be guessable)."""
    return secrets.token_hex(8)


@dataclass
class Session:
    """State of one robot connection."""

    id: str
    peer: str
    path: str
    upstream_url: str
    mode: str
    exec_steps: int | None
    contract_name: str | None
    contract_version: int | None
    guard: SafetyGuard
    started_at: float = field(default_factory=time.time)
    upstream: Any = None  # upstream.UpstreamClient | None (None after a fault dropped it)
    upstream_metadata: dict[str, Any] = field(default_factory=dict)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    state: str = "active"  # "active" | "closed"
    episode: int = 0
    chunks: int = 0  # answered requests, all episodes
    episode_chunks: int = 0
    holds: int = 0
    alarms: int = 0
    faults: int = 0
    violations: Counter[str] = field(default_factory=Counter)
    fault: dict[str, Any] | None = None  # the latched fault, None when healthy
    last_report: dict[str, Any] | None = None
    last_horizon: int | None = None
    last_dtype: np.dtype | None = None
    outcome: dict[str, Any] | None = None
    ended_at: float | None = None
    end_reason: str | None = None
    #: sample dispersion's totals (``ExtraSamples.summary()``: n, extra inferences, missing, ...), None when off
    samples: dict[str, Any] | None = None

    @property
    def monitor_only(self) -> bool:
        return self.contract_name is None

    def hold_dtype(self) -> np.dtype:
        """dtype of hold chunks: the upstream's float dtype once seen, else float32 (openpi clients' usual)."""
        if self.last_dtype is not None and self.last_dtype.kind == "f":
            return self.last_dtype
        return np.dtype(np.float32) if self.last_dtype is None else np.dtype(np.float64)

    def new_episode(self) -> None:
        self.guard.reset()
        self.episode += 1
        self.episode_chunks = 0

    def summary(self) -> dict[str, Any]:
        """Short JSON-safe view for listings."""
        return {
            "session_id": self.id,
            "state": self.state,
            "peer": self.peer,
            "path": self.path,
            "started_at": self.started_at,
            "ended_at": self.ended_at,
            "contract": self.contract_name,
            "contract_version": self.contract_version,
            "mode": self.mode,
            "exec_steps": self.exec_steps,
            "monitor_only": self.monitor_only,
            "episode": self.episode,
            "chunks": self.chunks,
            "holds": self.holds,
            "alarms": self.alarms,
            "faults": self.faults,
            "violations": sum(self.violations.values()),
            "faulted": self.fault is not None,
            "outcome": self.outcome,
        }

    def detail(self) -> dict[str, Any]:
        """Everything ``GET /v1/sessions/{id}`` shows."""
        d = self.summary()
        d.update(
            {
                "upstream": self.upstream_url,
                "upstream_connected": _is_open(self.upstream),
                "upstream_metadata": self.upstream_metadata,
                "violation_counts": dict(self.violations),
                "episode_chunks": self.episode_chunks,
                "fault": self.fault,
                "latest_report": self.last_report,
                "guard": self.guard.summary(),
                "end_reason": self.end_reason,
                "samples": self.samples,
            }
        )
        return to_jsonable(d)


def _is_open(conn: Any) -> bool:
    return conn is not None and bool(conn.is_open)


class SessionRegistry:
    """Active sessions plus the most recent ``keep`` finished ones (oldest finished evicted first)."""

    def __init__(self, keep: int = 1000) -> None:
        self.keep = keep
        self._sessions: OrderedDict[str, Session] = OrderedDict()

    def add(self, session: Session) -> None:
        self._sessions[session.id] = session

    def get(self, session_id: str) -> Session | None:
        return self._sessions.get(session_id)

    def close(self, session: Session, reason: str) -> None:
        session.state = "closed"
        session.ended_at = time.time()
        session.end_reason = reason
        self._sessions.move_to_end(session.id)
        closed = [s for s in self._sessions.values() if s.state == "closed"]
        for s in closed[: max(0, len(closed) - self.keep)]:
            del self._sessions[s.id]

    def all(self) -> list[Session]:
        return list(self._sessions.values())

    def active(self) -> list[Session]:
        return [s for s in self._sessions.values() if s.state == "active"]
