"""The store's upkeep: proxy instances, sessions a killed proxy left open, and audit retention.

Mixed into ``store.Store`` (it uses its connection and lock); see store.py's docstring for the rules.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import sqlite3
import threading
import time

log = logging.getLogger("safecontract.proxy.store")

RESTART_END = {"reason": "restart",
               "detail": "the proxy serving this session stopped without closing it (killed or crashed); "
                         "closed when a proxy next started on this database"}


class StoreUpkeep:
    """Instances, orphaned sessions and retention (``Store`` provides ``_conn``, ``_lock``, ``instance``)."""

    _conn: sqlite3.Connection
    _lock: threading.Lock
    instance: str | None

    def register_instance(self) -> str:
        """Register this process as a proxy instance (the owner of the sessions it writes)."""
        self.instance = secrets.token_hex(8)
        now = time.time()
        with self._lock:
            self._conn.execute("INSERT INTO instances(id, host, pid, started_at, heartbeat_at) VALUES (?,?,?,?,?)",
                               (self.instance, socket.gethostname(), os.getpid(), now, now))
        return self.instance

    def heartbeat(self) -> None:
        if self.instance is not None:
            with self._lock:
                self._conn.execute("UPDATE instances SET heartbeat_at=? WHERE id=?", (time.time(), self.instance))

    def close_orphaned_sessions(self, *, stale_after_s: float = 30.0) -> list[str]:
        """End (reason ``restart``) the open sessions whose proxy is gone; their ids."""
        now = time.time()
        host = socket.gethostname()
        with self._lock:
            rows = self._conn.execute(
                "SELECT s.session_id, s.owner, i.host, i.pid, i.heartbeat_at FROM sessions s "
                "LEFT JOIN instances i ON i.id = s.owner WHERE s.ended_at IS NULL"
            ).fetchall()
            gone = [sid for sid, owner, ihost, pid, beat in rows if owner != self.instance and (
                beat is None or beat < now - stale_after_s or (ihost == host and not _pid_alive(int(pid))))]
            if not gone:
                return []
            payload = json.dumps(RESTART_END, separators=(",", ":"))
            self._conn.execute("BEGIN")
            try:
                self._conn.executemany("INSERT INTO audit(time, session_id, kind, payload) VALUES (?,?,?,?)",
                                       [(now, sid, "session_end", payload) for sid in gone])
                self._conn.executemany("UPDATE sessions SET ended_at=?, summary=? WHERE session_id=?",
                                       [(now, payload, sid) for sid in gone])
                self._conn.execute(
                    "DELETE FROM instances WHERE id != ? AND heartbeat_at < ? AND id NOT IN "
                    "(SELECT owner FROM sessions WHERE ended_at IS NULL AND owner IS NOT NULL)",
                    (self.instance or "", now - stale_after_s))
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
        log.warning("closed %d session(s) left open by a proxy that is gone (reason: restart)", len(gone))
        return gone

    def prune_audit(self, *, max_rows: int = 0, max_age_s: float = 0.0, batch: int = 10_000) -> int:
        """Delete the oldest audit rows (and recorded rollout chunks, by the same bounds) beyond ``max_rows`` or
        older than ``max_age_s`` (0 = no bound), ``batch`` rows per transaction (the lock is released in
        between); audit rows deleted."""
        deleted = self._prune("audit", max_rows, max_age_s, batch)
        rollouts = self._prune("rollout_chunks", max_rows, max_age_s, batch)
        if deleted:
            with self._lock:
                oldest = self._conn.execute("SELECT time FROM audit ORDER BY id LIMIT 1").fetchone()
                self._conn.execute("DELETE FROM sessions WHERE ended_at IS NOT NULL AND ended_at < ?",
                                   (oldest[0] if oldest else time.time(),))
            log.info("audit retention: deleted %d row(s)", deleted)
        if rollouts:
            log.info("audit retention: deleted %d recorded rollout chunk(s)", rollouts)
        return deleted

    def _prune(self, table: str, max_rows: int, max_age_s: float, batch: int) -> int:
        deleted = 0
        while True:
            with self._lock:
                head = self._conn.execute(f"SELECT MIN(id), MAX(id) FROM {table}").fetchone()
                if head[0] is None:
                    break
                cut = int(head[1]) - max_rows if max_rows else 0  # ids <= cut are beyond the row bound
                if max_age_s:
                    newer = self._conn.execute(f"SELECT id FROM {table} WHERE time >= ? ORDER BY id LIMIT 1",
                                               (time.time() - max_age_s,)).fetchone()
                    cut = max(cut, (int(newer[0]) if newer else int(head[1]) + 1) - 1)
                upto = min(cut, int(head[0]) + batch - 1)
                if upto < int(head[0]):
                    break
                deleted += self._conn.execute(f"DELETE FROM {table} WHERE id <= ?", (upto,)).rowcount
        return deleted


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True
