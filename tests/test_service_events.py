"""EventBus, Store and AuditWriter: the service's plumbing, without any network."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from safecontract.proxy.service.auth import Authenticator, AuthResult, parse_authorization, tokens_equal
from safecontract.proxy.service.config import ProxyConfig, default_db_path
from safecontract.proxy.service.events import EventBus
from safecontract.proxy.service.store import AUDIT_KINDS, AuditWriter, Store, to_jsonable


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
