"""kill -9 under load: nothing acknowledged is lost, open sessions are closed at the next start.

Three times: a proxy child process serves four streaming robots (every third chunk out of bounds,
so violations and holds are audited), takes contract PUTs and outcome POSTs, and is SIGKILLed
mid-stream. Before each kill the test reads what was acknowledged (store.py's definition: contract
versions answered 200, audit rows visible through ``GET /v1/audit``, outcomes answered with
``persisted: true``); after a restart on the same database all of it must be there, unchanged,
and every session that was open at the kill must be ended with reason ``restart``. A last restart
with ``--audit-max-rows`` shows the retention. Figures are printed with the prefix ``RELIABILITY``.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import pytest
import websockets.exceptions
import websockets.sync.client

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.server import ProxyProcess
from safecontract.wire import msgpack_numpy as wire

sys.path.insert(0, str(Path(__file__).parent))
from reliability_kit import D, ScriptedUpstream, compliant, observation

pytestmark = pytest.mark.slow  # four proxy processes and a few seconds of load each: ~25 s

TOKEN = "durable-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CYCLES = 3
ROBOTS = 4


def _answer(index: int, path: str) -> bytes:
    chunk = compliant(index)
    if index % 3 == 2:
        chunk[:, 0] = 5.0  # out of bounds: a violation event (audited)
    return wire.packb({"actions": chunk})


def _stream(url: str, stop: threading.Event, sessions: list[str]) -> None:
    """One robot at ~20 Hz until ``stop`` or until the proxy dies under it."""
    try:
        with websockets.sync.client.connect(url, compression=None, max_size=None, open_timeout=10) as ws:
            sessions.append(wire.unpackb(ws.recv(timeout=10))["safety"]["session_id"])
            i = 0
            while not stop.is_set():
                ws.send(wire.packb(observation(i)))
                ws.recv(timeout=10)
                i += 1
                time.sleep(0.05)
    except (OSError, websockets.exceptions.WebSocketException):
        pass  # the SIGKILL


def _audit(url: str, limit: int = 10_000) -> list[dict]:
    """Every audit row visible now. A short page means caught up: while robots stream, rows keep
    arriving, and waiting for an empty page could page on for ever on a slow machine."""
    rows, after = [], 0
    with httpx.Client(timeout=30) as http:
        while True:
            page = http.get(f"{url}/v1/audit", params={"after": after, "limit": limit}).json()
            rows += page["events"]
            if len(page["events"]) < limit:
                return rows
            after = page["next_after"]


def _spawn(upstream: ScriptedUpstream, db: Path, tmp: Path, *extra: str) -> ProxyProcess:
    return ProxyProcess.spawn(["--upstream", upstream.url, "--contract", "arm", "--db", str(db),
                               "--log-level", "error", *extra],
                              env={"SAFECONTRACT_TOKEN": TOKEN}, log_path=str(tmp / "proxy.log"))


def test_sigkill_under_load_loses_nothing_acknowledged() -> None:
    box = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=D)
    totals = {"versions": 0, "rows": 0, "outcomes": 0, "restart_closed": 0}
    with tempfile.TemporaryDirectory() as tmp_name, ScriptedUpstream(_answer) as upstream:
        tmp = Path(tmp_name)
        db = tmp / "state" / "safecontract.db"
        version = 0
        open_at_kill: list[str] = []
        acknowledged_rows: dict[int, dict] = {}
        acknowledged_outcomes: dict[str, int] = {}
        for cycle in range(CYCLES + 1):
            proxy = _spawn(upstream, db, tmp)
            stop, robots = threading.Event(), []
            try:
                before_rows = {r["id"]: r for r in _audit(proxy.http_url)}
                if cycle:  # what the previous process acknowledged is all there, unchanged
                    assert all(before_rows.get(i) == r for i, r in acknowledged_rows.items()), "audit rows lost"
                    versions = httpx.get(f"{proxy.http_url}/v1/contracts/arm/versions").json()["versions"]
                    assert [v["version"] for v in versions] == list(range(1, version + 1))
                    for sid in open_at_kill:
                        record = httpx.get(f"{proxy.http_url}/v1/sessions/{sid}").json()
                        assert record["end_reason"] == "restart" and record["ended_at"] is not None, record
                        assert any(r["kind"] == "session_end" and r["session_id"] == sid
                                   and r["payload"]["reason"] == "restart" for r in before_rows.values())
                    for sid, outcome in acknowledged_outcomes.items():
                        assert httpx.get(f"{proxy.http_url}/v1/sessions/{sid}").json()["outcome"]["steps"] == outcome
                    totals["restart_closed"] += len(open_at_kill)
                if cycle == CYCLES:
                    break
                r = httpx.put(f"{proxy.http_url}/v1/contracts/arm", json=box.to_dict(), headers=AUTH, timeout=30)
                assert r.status_code == 200
                version = r.json()["version"]
                sessions: list[str] = []
                robots = [threading.Thread(target=_stream, args=(proxy.ws_url, stop, sessions)) for _ in range(ROBOTS)]
                for t in robots:
                    t.start()
                time.sleep(1.5)
                acknowledged_outcomes.clear()
                for k, sid in enumerate(list(sessions)[:2]):  # outcomes of live sessions, during the load
                    r = httpx.post(f"{proxy.http_url}/v1/sessions/{sid}/outcome", headers=AUTH,
                                   json={"success": False, "steps": 100 + k, "coverage": None}, timeout=30)
                    assert r.status_code == 200 and r.json()["persisted"] is True
                    acknowledged_outcomes[sid] = 100 + k
                r = httpx.put(f"{proxy.http_url}/v1/contracts/arm", json=box.to_dict(), headers=AUTH, timeout=30)
                version = r.json()["version"]
                time.sleep(0.3)
                acknowledged_rows = {r["id"]: r for r in _audit(proxy.http_url)}
                open_at_kill = list(sessions)
            finally:
                if cycle < CYCLES:
                    assert proxy.kill() == -9  # SIGKILL while the robots are still streaming
                    stop.set()
                    for t in robots:
                        t.join(15)
                else:
                    proxy.terminate()
            assert len(open_at_kill) == ROBOTS
            totals["versions"] = version
            totals["rows"] = len(acknowledged_rows)
            totals["outcomes"] += len(acknowledged_outcomes)
        kinds = {r["kind"] for r in acknowledged_rows.values()}
        assert {"session_start", "violation", "session_end", "outcome"} <= kinds

        # Retention: a proxy started with a row bound deletes the oldest rows beyond it.
        proxy = _spawn(upstream, db, tmp, "--audit-max-rows", "100")
        try:
            kept = _audit(proxy.http_url)
        finally:
            proxy.terminate()
    newest = sorted(acknowledged_rows)[-1]
    assert len(kept) == 100 and kept[-1]["id"] >= newest
    print(f"RELIABILITY kill -9 x {CYCLES} under load ({ROBOTS} robots): 0 of {totals['versions']} contract "
          f"versions, 0 of {totals['rows']} audit rows and 0 of {totals['outcomes']} outcomes lost; "
          f"{totals['restart_closed']} sessions open at a kill ended with reason 'restart' at the next start; "
          f"--audit-max-rows 100 kept the newest {len(kept)} rows")
