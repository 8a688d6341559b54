"""EventBus, Store and AuditWriter: the service's plumbing, without any network."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from safecontract.proxy.service.audit_writer import AuditWriter
from safecontract.proxy.service.auth import Authenticator, AuthResult, parse_authorization, tokens_equal
from safecontract.proxy.service.config import ProxyConfig, default_db_path
from safecontract.proxy.service.events import Event, EventBus
from safecontract.proxy.service.store import AUDIT_KINDS, Store, to_jsonable


def test_publish_delivers_in_order_to_every_subscriber() -> None:
    bus = EventBus()
    a = bus.subscribe("a")
    b = bus.subscribe("b", kinds=["fault"])
    bus.publish("chunk", "s1", {"chunk": 0})
    bus.publish("fault", "s1", {"kind": "timeout"})
    got_a = a.get_batch(10, timeout=0)
    assert [e.kind for e in got_a] == ["chunk", "fault"]
    assert got_a[0].seq < got_a[1].seq
    got_b = b.get_batch(10, timeout=0)
    assert [e.kind for e in got_b] == ["fault"] and got_b[0].payload == {"kind": "timeout"}


def test_full_queue_drops_oldest_and_counts() -> None:
    bus = EventBus()
    sub = bus.subscribe("slow", maxsize=3)
    for i in range(10):
        bus.publish("chunk", "s", {"i": i})
    assert sub.dropped == 7
    assert [e.payload["i"] for e in sub.get_batch(10, timeout=0)] == [7, 8, 9]
    assert bus.stats()["slow"]["dropped"] == 7


def test_publish_never_blocks_on_a_stuck_subscriber() -> None:
    bus = EventBus()
    bus.subscribe("never-read", maxsize=10)
    t0 = time.perf_counter()
    for _ in range(20_000):
        bus.publish("chunk", "s")
    per_event = (time.perf_counter() - t0) / 20_000
    assert per_event < 200e-6  # microseconds in practice; a blocking queue would hang here
    assert bus.stats()["never-read"]["dropped"] == 20_000 - 10


def test_get_batch_waits_then_times_out_and_close_wakes() -> None:
    bus = EventBus()
    sub = bus.subscribe("x")
    t0 = time.monotonic()
    assert sub.get_batch(5, timeout=0.05) == []
    assert time.monotonic() - t0 >= 0.04
    threading.Timer(0.05, lambda: bus.publish("alarm", "s")).start()
    assert sub.get(timeout=2.0).kind == "alarm"
    threading.Timer(0.05, sub.close).start()
    assert sub.get(timeout=2.0) is None
    bus.publish("alarm", "s")  # closed: no longer delivered
    assert len(sub) == 0


def test_unknown_kinds_are_rejected() -> None:
    bus = EventBus()
    with pytest.raises(ValueError, match="unknown event kind"):
        bus.publish("nonsense", "s")
    with pytest.raises(ValueError, match="unknown event kinds"):
        bus.subscribe("x", kinds=["chunk", "nope"])


def test_concurrent_publishers_lose_nothing_when_queue_is_large() -> None:
    bus = EventBus()
    sub = bus.subscribe("all", maxsize=100_000)

    def pub() -> None:
        for _ in range(2000):
            bus.publish("chunk", "s")

    threads = [threading.Thread(target=pub) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    events = sub.get_batch(100_000, timeout=0)
    assert len(events) == 8000 and sub.dropped == 0
    assert len({e.seq for e in events}) == 8000


def test_store_contract_versions_and_soft_delete(tmp_path) -> None:
    store = Store(tmp_path / "db.sqlite")
    assert store.put_contract("arm", {"v": 1}) == 1
    assert store.put_contract("arm", {"v": 2}, source="calibrate") == 2
    assert store.get_contract("arm").body == {"v": 2}
    assert store.get_contract("arm", 1).body == {"v": 1}
    assert store.get_contract("arm", 3) is None
    assert [v["version"] for v in store.contract_versions("arm")] == [1, 2]
    assert store.list_contracts()[0]["n_versions"] == 2
    assert store.delete_contract("arm") is True
    assert store.delete_contract("arm") is False
    assert store.get_contract("arm") is None and store.contract_versions("arm") is None
    assert store.put_contract("arm", {"v": 3}) == 3  # numbering continues after a delete
    store.close()
    reopened = Store(tmp_path / "db.sqlite")
    assert reopened.get_contract("arm").body == {"v": 3}
    assert reopened.get_contract("arm", 1).body == {"v": 1}
    reopened.close()


def test_audit_writer_batches_and_flush_means_committed(tmp_path) -> None:
    store = Store(tmp_path / "db.sqlite")
    bus = EventBus()
    writer = AuditWriter(store, bus, flush_interval=0.02)
    writer.start()
    bus.publish("session_start", "s1", {"contract": "arm", "contract_version": 1, "mode": "clip", "upstream": "ws://x"})
    for i in range(50):
        bus.publish("chunk", "s1", {"raw": np.zeros((2, 2))})  # not audited
        bus.publish("violation", "s1", {"chunk": i, "counts": {"bounds": 1}, "violations": [{"value": math.nan}]})
    bus.publish("outcome", "s1", {"success": True, "steps": 10, "coverage": None})
    bus.publish("session_end", "s1", {"reason": "done"})
    assert writer.flush(5.0)
    # A second connection sees it: it is committed, not just buffered.
    other = Store(tmp_path / "db.sqlite")
    rows = other.audit(session_id="s1")
    assert [r["kind"] for r in rows].count("violation") == 50
    assert rows[1]["payload"]["violations"][0]["value"] is None  # NaN stored as null (strict JSON)
    rec = other.session_record("s1")
    assert rec["contract"] == "arm" and rec["outcome"]["success"] is True and rec["ended_at"] is not None
    assert set(r["kind"] for r in rows) <= set(AUDIT_KINDS)
    writer.stop()
    other.close()
    store.close()


def test_to_jsonable_is_strict_json() -> None:
    out = to_jsonable({"a": np.float32(1.5), "b": [math.inf, -math.nan], b"k": np.arange(3), "d": b"xyz"})
    assert out == {"a": 1.5, "b": [None, None], "k": [0, 1, 2], "d": {"bytes": 3}}


def test_auth_header_parsing_and_decisions() -> None:
    assert parse_authorization("Bearer abc") == "abc"
    assert parse_authorization("api-key  abc ") == "abc"
    assert parse_authorization("Basic abc") is None and parse_authorization("Bearer") is None
    assert tokens_equal("secret-token", "secret-token") and not tokens_equal("secret-token", "secret-tokeN")
    auth = Authenticator("secret-token")
    assert auth.check_mutating("Bearer secret-token") is AuthResult.OK
    assert auth.check_mutating("Api-Key wrong") is AuthResult.INVALID
    assert auth.check_mutating(None) is AuthResult.MISSING
    assert Authenticator(None).check_mutating("Bearer x") is AuthResult.NOT_CONFIGURED
    assert Authenticator(None, insecure_no_token=True).check_mutating(None) is AuthResult.OK


def test_config_validation_messages() -> None:
    with pytest.raises(ValueError, match="ws://"):
        ProxyConfig(upstream="http://x")
    with pytest.raises(ValueError, match="--mode"):
        ProxyConfig(upstream="ws://x", mode="clamp")
    with pytest.raises(ValueError, match="needs a token"):
        ProxyConfig(upstream="ws://x", require_robot_token=True)
    with pytest.raises(ValueError, match="upstream-timeout"):
        ProxyConfig(upstream="ws://x", upstream_timeout=0)


def test_default_db_path_honours_env(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("SAFECONTRACT_DB", str(tmp_path / "x.db"))
    assert default_db_path() == tmp_path / "x.db"
    monkeypatch.delenv("SAFECONTRACT_DB")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert default_db_path() == tmp_path / "safecontract" / "safecontract.db"


def test_drops_are_counted_per_session_for_the_session_report() -> None:
    from safecontract.proxy.service.events import EventBus

    bus = EventBus()
    slow = bus.subscribe("rerun:test", maxsize=2)
    for i in range(5):
        bus.publish("chunk", "s1" if i < 3 else "s2", {"chunk": i})
    assert slow.dropped == 3
    assert bus.drops_for_session("s1") == {"rerun:test": 3} and bus.drops_for_session("s2") == {"rerun:test": 0}


# ---------------------------------------------------------------------------------- hardening (issue 14)


def _events(n: int, session: str = "s1") -> list[Event]:
    return [Event(i, "violation", session, 1000.0 + i, {"chunk": i}) for i in range(n)]


def test_sessions_left_open_by_a_dead_proxy_are_closed_with_reason_restart(tmp_path) -> None:
    import sqlite3

    db = tmp_path / "db.sqlite"
    first = Store(db)
    first.register_instance()
    first.write_events([Event(1, "session_start", "dead", 1.0, {"mode": "clip"})])
    first.close()
    with sqlite3.connect(db) as raw:  # that proxy's pid no longer exists (SIGKILLed)
        raw.execute("UPDATE instances SET pid=?", (2**22 + 12345,))
    alive = Store(db)
    alive.register_instance()
    alive.write_events([Event(2, "session_start", "mine", 2.0, {"mode": "clip"})])
    other = Store(db)  # a second live proxy on the same database (this process: its pid is alive)
    other.register_instance()
    assert other.close_orphaned_sessions() == ["dead"]  # "mine" belongs to a live proxy
    record = other.session_record("dead")
    assert record["end_reason"] == "restart" and record["ended_at"] is not None
    assert [r["payload"]["reason"] for r in other.audit(session_id="dead", kind="session_end")] == ["restart"]
    assert other.session_record("mine")["ended_at"] is None
    with sqlite3.connect(db) as raw:  # a live-looking pid whose heartbeat stopped long ago
        raw.execute("UPDATE instances SET heartbeat_at=0 WHERE id=?", (alive.instance,))
    assert other.close_orphaned_sessions(stale_after_s=30.0) == ["mine"]
    for s in (alive, other):
        s.close()


def test_audit_retention_deletes_the_oldest_rows(tmp_path) -> None:
    store = Store(tmp_path / "db.sqlite")
    store.write_events(_events(25))
    assert store.prune_audit(max_rows=10, batch=4) == 15
    rows = store.audit()
    assert len(rows) == 10 and rows[0]["payload"]["chunk"] == 15 and rows[-1]["payload"]["chunk"] == 24
    assert store.prune_audit(max_rows=10) == 0 and store.prune_audit() == 0  # 0 = unbounded
    # By age: every row above is from 1970; rows written "now" stay.
    store.write_events([Event(99, "violation", "s2", time.time(), {"chunk": 99})])
    assert store.prune_audit(max_age_s=3600.0) == 10
    assert [r["session_id"] for r in store.audit()] == ["s2"]
    store.close()


def test_a_version_1_database_is_migrated(tmp_path) -> None:
    import sqlite3

    db = tmp_path / "v1.sqlite"
    with sqlite3.connect(db) as raw:
        raw.executescript(
            "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);"
            "INSERT INTO meta VALUES ('schema_version', '1');"
            "CREATE TABLE sessions (session_id TEXT PRIMARY KEY, started_at REAL NOT NULL, ended_at REAL, "
            "contract TEXT, contract_version INTEGER, mode TEXT, upstream TEXT, outcome TEXT, summary TEXT);"
            "INSERT INTO sessions(session_id, started_at) VALUES ('old', 1.0);")
    store = Store(db)
    store.register_instance()
    assert store.close_orphaned_sessions() == ["old"]  # an open session of a pre-v2 proxy
    store.close()
    with sqlite3.connect(db) as raw:
        assert raw.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == "2"


def test_beyond_loopback_robots_need_the_token_unless_told_otherwise() -> None:
    assert not ProxyConfig(upstream="ws://x").robot_token_required
    assert ProxyConfig(upstream="ws://x", host="0.0.0.0", token="t" * 8).robot_token_required
    assert not ProxyConfig(upstream="ws://x", host="0.0.0.0", insecure_no_robot_token=True).robot_token_required
    assert ProxyConfig(upstream="ws://x", host="::1").robot_token_required is False
    with pytest.raises(ValueError, match="insecure-no-robot-token"):
        ProxyConfig(upstream="ws://x", host="192.168.1.5")
    with pytest.raises(ValueError, match="max_small_body_bytes must be"):
        ProxyConfig(upstream="ws://x", max_small_body_bytes=0)
