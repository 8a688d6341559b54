"""SQLite persistence: contracts with version history, the audit log, and recorded rollouts.

Durability, stated honestly:

- **Contracts** (``PUT``, ``calibrate``, ``DELETE``) are written synchronously: the transaction is
  committed with ``PRAGMA synchronous=FULL`` before the REST call answers 200, so an acknowledged
  contract survives a process kill and a power cut.
- **Audit events** (sessions, violations, holds, faults, alarms, resets, outcomes) go through the
  EventBus to the ``AuditWriter`` thread, which commits them in batches (WAL,
  ``synchronous=NORMAL``) at most ``flush_interval`` (default 50 ms) after they were published.
  A committed batch survives a process kill (SIGKILL); the last batches before a power cut may be
  lost. "Acknowledged" for an audit event means: visible through ``GET /v1/audit`` (which reads
  the database, so it only shows committed rows) or ``AuditWriter.flush()`` returned True.
  A robot request never waits for the database.

- **Recorded rollouts** (``--record-rollouts``, off by default): each chunk event carries its raw actions and a
  few observation values; the same writer stores them in ``rollout_chunks`` (never audit rows), with the
  same durability, and ``stored_rollouts`` joins them with the episodes' ``outcome`` rows for
  ``POST /v1/contracts/{name}/calibrate-policy/sessions``.

Deleting a contract hides it (404 afterwards) but keeps its versions for the audit trail; a later
PUT of the same name continues the version numbering.

Retention (``prune_audit``, run by the audit writer): audit rows beyond ``audit_max_rows`` or older
than ``audit_max_age_days`` are deleted, oldest first, with the records of sessions that ended before
the oldest row kept; recorded rollout chunks by the same bounds. Sessions a killed proxy left open are
closed when a proxy starts on the database (``close_orphaned_sessions``: a ``session_end`` row with
reason ``restart``). Each proxy process registers an *instance* (its sessions' owner) and heartbeats
it, so proxies sharing one database close only the sessions of a proxy that is gone (its pid is dead
on this host, or its heartbeat is older than ``stale_after_s``).
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safecontract.proxy.service.events import EVENT_KINDS, Event
from safecontract.proxy.service.store_upkeep import StoreUpkeep
from safecontract.wire.json_safe import json_safe

log = logging.getLogger("safecontract.proxy.store")

SCHEMA_VERSION = 2  # 2: sessions.owner and the instances table (version 1 is migrated on open)
# Audited event kinds: everything except the per-chunk stream (that goes to metrics/dashboard).
AUDIT_KINDS: tuple[str, ...] = tuple(k for k in EVENT_KINDS if k != "chunk")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS contract_names (
    name TEXT PRIMARY KEY,
    latest INTEGER NOT NULL,
    deleted_at REAL
);
CREATE TABLE IF NOT EXISTS contract_versions (
    name TEXT NOT NULL,
    version INTEGER NOT NULL,
    body TEXT NOT NULL,
    created_at REAL NOT NULL,
    source TEXT NOT NULL,
    PRIMARY KEY (name, version)
);
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    session_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    payload TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS audit_by_session ON audit (session_id, id);
CREATE INDEX IF NOT EXISTS audit_by_kind ON audit (kind, id);
CREATE TABLE IF NOT EXISTS sessions (
    session_id TEXT PRIMARY KEY,
    started_at REAL NOT NULL,
    ended_at REAL,
    contract TEXT,
    contract_version INTEGER,
    mode TEXT,
    upstream TEXT,
    outcome TEXT,
    summary TEXT,
    owner TEXT
);
CREATE TABLE IF NOT EXISTS rollout_chunks (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    session_id TEXT NOT NULL,
    episode INTEGER NOT NULL,
    chunk INTEGER NOT NULL,
    policy TEXT,
    record TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS rollouts_by_policy ON rollout_chunks (policy, session_id, episode, chunk);
CREATE TABLE IF NOT EXISTS instances (
    id TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    started_at REAL NOT NULL,
    heartbeat_at REAL NOT NULL
);
"""



def to_jsonable(obj: Any, *, max_array: int = 4096) -> Any:
    """Strict-JSON-safe copy (NaN/Inf -> None, big arrays summarised): Starlette refuses NaN."""
    return json_safe(obj, max_array=max_array)


def dumps(obj: Any) -> str:
    return json.dumps(to_jsonable(obj), separators=(",", ":"), allow_nan=False)


@dataclass(frozen=True)
class ContractRecord:
    name: str
    version: int
    body: dict[str, Any]
    created_at: float
    source: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "created_at": self.created_at,
            "source": self.source,
            "contract": self.body,
        }


class Store(StoreUpkeep):
    """One SQLite connection shared under a lock by the REST handlers and the audit writer.

    A single connection (rather than one per thread) keeps ``:memory:`` databases working for
    tests and serialises writers without SQLITE_BUSY retries; every operation is short. Instances,
    orphaned sessions and retention: ``store_upkeep.StoreUpkeep``.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).expanduser().parent.mkdir(parents=True, exist_ok=True)
            self.path = str(Path(self.path).expanduser())
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._conn.execute("PRAGMA busy_timeout=5000")
        if self.path != ":memory:":
            mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                log.warning("SQLite at %s refused WAL (journal_mode=%s)", self.path, mode)
        self._conn.execute("PRAGMA synchronous=NORMAL")
        with self._lock:
            self._conn.executescript(_SCHEMA)
            row = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                self._conn.execute(
                    "INSERT INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                )
            elif int(row[0]) == 1:  # additive: the owner column (the instances table exists by now)
                self._conn.execute("ALTER TABLE sessions ADD COLUMN owner TEXT")
                self._conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION),))
            elif int(row[0]) != SCHEMA_VERSION:
                raise ValueError(
                    f"database {self.path} has schema version {row[0]}, this proxy needs {SCHEMA_VERSION}"
                )
        self._closed = False
        self.instance: str | None = None  # set by register_instance(): the owner of new sessions

    # ------------------------------------------------------------------ contracts

    def put_contract(self, name: str, body: dict[str, Any], *, source: str = "put") -> int:
        """Store a new version of ``name`` (committed durably before returning); its number."""
        text = dumps(body)
        now = time.time()
        with self._lock:
            self._conn.execute("PRAGMA synchronous=FULL")
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                row = self._conn.execute(
                    "SELECT MAX(version) FROM contract_versions WHERE name=?", (name,)
                ).fetchone()
                version = int(row[0] or 0) + 1
                self._conn.execute(
                    "INSERT INTO contract_versions(name, version, body, created_at, source) VALUES (?,?,?,?,?)",
                    (name, version, text, now, source),
                )
                self._conn.execute(
                    "INSERT INTO contract_names(name, latest, deleted_at) VALUES (?,?,NULL) "
                    "ON CONFLICT(name) DO UPDATE SET latest=excluded.latest, deleted_at=NULL",
                    (name, version),
                )
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            finally:
                self._conn.execute("PRAGMA synchronous=NORMAL")
        return version

    def get_contract(self, name: str, version: int | None = None) -> ContractRecord | None:
        """The latest (or the given) version of a contract that is not deleted."""
        with self._lock:
            head = self._conn.execute(
                "SELECT latest FROM contract_names WHERE name=? AND deleted_at IS NULL", (name,)
            ).fetchone()
            if head is None:
                return None
            v = int(head[0]) if version is None else version
            row = self._conn.execute(
                "SELECT version, body, created_at, source FROM contract_versions WHERE name=? AND version=?",
                (name, v),
            ).fetchone()
        if row is None:
            return None
        return ContractRecord(name, int(row[0]), json.loads(row[1]), float(row[2]), str(row[3]))

    def list_contracts(self) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._conn.execute(
                "SELECT n.name, n.latest, v.created_at, v.source, "
                "(SELECT COUNT(*) FROM contract_versions c WHERE c.name=n.name) "
                "FROM contract_names n JOIN contract_versions v ON v.name=n.name AND v.version=n.latest "
                "WHERE n.deleted_at IS NULL ORDER BY n.name"
            ).fetchall()
        return [
            {"name": r[0], "version": int(r[1]), "updated_at": float(r[2]), "source": r[3], "n_versions": int(r[4])}
            for r in rows
        ]

    def contract_versions(self, name: str) -> list[dict[str, Any]] | None:
        """Version history of a live contract (None if unknown or deleted)."""
        with self._lock:
            head = self._conn.execute(
                "SELECT 1 FROM contract_names WHERE name=? AND deleted_at IS NULL", (name,)
            ).fetchone()
            if head is None:
                return None
            rows = self._conn.execute(
                "SELECT version, created_at, source FROM contract_versions WHERE name=? ORDER BY version",
                (name,),
            ).fetchall()
        return [{"version": int(r[0]), "created_at": float(r[1]), "source": r[2]} for r in rows]

    def delete_contract(self, name: str) -> bool:
        """Hide a contract (its versions stay for the audit trail). False if it was not live."""
        with self._lock:
            self._conn.execute("PRAGMA synchronous=FULL")
            try:
                cur = self._conn.execute(
                    "UPDATE contract_names SET deleted_at=? WHERE name=? AND deleted_at IS NULL",
                    (time.time(), name),
                )
            finally:
                self._conn.execute("PRAGMA synchronous=NORMAL")
        return cur.rowcount > 0

    # ------------------------------------------------------------------ audit

    def write_events(self, events: Iterable[Event]) -> int:
        """Append events to the audit log in one transaction; the number written."""
        rows = []
        session_ops: list[tuple[str, tuple[Any, ...]]] = []
        rollout_rows = []
        for ev in events:
            p = ev.payload
            if ev.kind == "chunk":  # never an audit row: the rollout record, when the proxy records them
                r = p.get("rollout")
                if r is not None:
                    rollout_rows.append((ev.time, ev.session_id, int(r["episode"]), int(p["chunk"]), r.get("policy"),
                                         dumps({k: r[k] for k in ("raw", "executed", "observation")})))
                continue
            payload = dumps(ev.payload)
            rows.append((ev.time, ev.session_id, ev.kind, payload))
            if ev.kind == "session_start":
                session_ops.append(
                    (
                        (
                            "INSERT OR REPLACE INTO sessions(session_id, started_at, contract, contract_version, mode, "
                            "upstream, owner) VALUES (?,?,?,?,?,?,?)"
                        ),
                        (ev.session_id, ev.time, p.get("contract"), p.get("contract_version"), p.get("mode"),
                         p.get("upstream"), self.instance),
                    )
                )
            elif ev.kind == "session_end":
                session_ops.append(
                    ("UPDATE sessions SET ended_at=?, summary=? WHERE session_id=?", (ev.time, payload, ev.session_id))
                )
            elif ev.kind == "outcome":
                session_ops.append(("UPDATE sessions SET outcome=? WHERE session_id=?", (payload, ev.session_id)))
        if not rows and not rollout_rows:
            return 0
        with self._lock:
            self._conn.execute("BEGIN")
            try:
                self._conn.executemany(
                    "INSERT INTO audit(time, session_id, kind, payload) VALUES (?,?,?,?)", rows
                )
                self._conn.executemany(
                    "INSERT INTO rollout_chunks(time, session_id, episode, chunk, policy, record) VALUES (?,?,?,?,?,?)",
                    rollout_rows)
                for sql, args in session_ops:
                    self._conn.execute(sql, args)
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
        return len(rows) + len(rollout_rows)

    def audit(
        self,
        *,
        session_id: str | None = None,
        kind: str | None = None,
        after: int = 0,
        limit: int = 1000,
    ) -> list[dict[str, Any]]:
        """Committed audit rows with ``id > after``, oldest first."""
        sql = "SELECT id, time, session_id, kind, payload FROM audit WHERE id > ?"
        args: list[Any] = [after]
        if session_id is not None:
            sql += " AND session_id = ?"
            args.append(session_id)
        if kind is not None:
            sql += " AND kind = ?"
            args.append(kind)
        sql += " ORDER BY id LIMIT ?"
        args.append(limit)
        with self._lock:
            rows = self._conn.execute(sql, args).fetchall()
        return [
            {"id": int(r[0]), "time": float(r[1]), "session_id": r[2], "kind": r[3], "payload": json.loads(r[4])}
            for r in rows
        ]

    def stored_rollouts(self, policy: str, *, since: float = 0.0, limit: int = 1000) -> tuple[list[dict], dict]:
        """The recorded episodes of POLICY (the upstream metadata's ``policy``) whose robot posted an outcome, as
        chunk records of ``POST /v1/contracts/{name}/calibrate-policy`` (``success``, ``chunks`` (H, D) each,
        ``executed``, ``observations``, ``id`` = SESSION/EPISODE), the newest ``limit`` started at or after
        ``since`` (Unix s), oldest first; and the counts left out (``no_outcome``: episodes no outcome names)."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT session_id, episode, chunk, time, record FROM rollout_chunks WHERE policy = ? AND time >= ? "
                "ORDER BY session_id, episode, chunk", (policy, since)).fetchall()
            sids = sorted({r[0] for r in rows})
            outcomes: dict[tuple[str, int], dict[str, Any]] = {}
            for i in range(0, len(sids), 500):
                part = sids[i:i + 500]
                for sid, payload in self._conn.execute(
                        "SELECT session_id, payload FROM audit WHERE kind = 'outcome' AND session_id IN "
                        f"({','.join('?' * len(part))}) ORDER BY id", part):
                    o = json.loads(payload)
                    outcomes[(sid, int(o.get("episode", 0)))] = o  # the last outcome of an episode wins
        episodes: dict[tuple[str, int], dict[str, Any]] = {}
        for sid, ep, _chunk, t, record in rows:
            e = episodes.setdefault((sid, ep), {"t": t, "chunks": [], "executed": [], "observations": []})
            r = json.loads(record)
            if r.get("raw") is None:
                e["held"] = True  # a fault: no upstream chunk (the episode is no calibration rollout)
                continue
            e["chunks"].append(r["raw"])
            e["executed"].append(int(r["executed"]) if r.get("executed") else len(r["raw"]))
            e["observations"].append(r.get("observation") or {})
        kept, skipped = [], {"no_outcome": 0, "held": 0}
        for key, e in sorted(episodes.items(), key=lambda kv: kv[1]["t"]):
            o = outcomes.get(key)
            if o is None or not isinstance(o.get("success"), bool):
                skipped["no_outcome"] += 1
            elif e.get("held") or not e["chunks"]:
                skipped["held"] += 1
            else:
                kept.append({"id": f"{key[0]}/{key[1]}", "success": o["success"], "chunks": e["chunks"],
                             "executed": e["executed"], "observations": e["observations"]})
        return kept[-limit:] if limit else kept, skipped

    def session_record(self, session_id: str) -> dict[str, Any] | None:
        """The persisted record of a session (from before a restart, too)."""
        with self._lock:
            r = self._conn.execute(
                "SELECT session_id, started_at, ended_at, contract, contract_version, mode, upstream, outcome, summary "
                "FROM sessions WHERE session_id=?",
                (session_id,),
            ).fetchone()
        if r is None:
            return None
        summary = json.loads(r[8]) if r[8] else None
        return {
            "session_id": r[0],
            "started_at": r[1],
            "ended_at": r[2],
            "contract": r[3],
            "contract_version": r[4],
            "mode": r[5],
            "upstream": r[6],
            "outcome": json.loads(r[7]) if r[7] else None,
            "summary": summary,
            "end_reason": summary.get("reason") if isinstance(summary, dict) else None,
            "persisted": True,
        }

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._conn.close()
                self._closed = True
