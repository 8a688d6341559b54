"""Nothing acknowledged is lost: SIGKILL the proxy process, start it again on the same database.

"Acknowledged" (store.py): a contract PUT/calibrate that answered 200 (committed before the answer);
an audit event that ``GET /v1/audit`` shows (it reads committed rows) or that an outcome POST
reported ``persisted: true`` for (the writer flushed it before the answer).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.server import ProxyProcess

sys.path.insert(0, str(Path(__file__).parent))
from upstream_fixtures import UpstreamServer

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

TOKEN = "persist-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _wait_for_audit(url: str, session_id: str, kinds: set[str], timeout: float = 10.0) -> list[dict]:
    deadline = time.monotonic() + timeout
    while True:
        rows = httpx.get(f"{url}/v1/audit", params={"session_id": session_id}).json()["events"]
        if kinds <= {r["kind"] for r in rows}:
            return rows
        if time.monotonic() > deadline:
            raise AssertionError(f"audit rows {[r['kind'] for r in rows]} lack {kinds}")
        time.sleep(0.05)


def test_contracts_and_audit_survive_sigkill(tmp_path) -> None:
    db = tmp_path / "state" / "safecontract.db"
    env = {"SAFECONTRACT_TOKEN": TOKEN}
    with UpstreamServer(horizon=8, dim=3) as upstream:
        first = ProxyProcess.spawn(
            ["--upstream", upstream.url, "--db", str(db), "--log-level", "warning"],
            env=env,
            log_path=str(tmp_path / "p1.log"),
        )
        try:
            contract = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=3)
            put1 = httpx.put(f"{first.http_url}/v1/contracts/arm", json=contract.to_dict(), headers=AUTH)
            put2 = httpx.put(
                f"{first.http_url}/v1/contracts/arm",
                json={**contract.to_dict(), "joint_names": ["x", "y", "z"]},
                headers=AUTH,
            )
            assert put1.status_code == put2.status_code == 200 and put2.json()["version"] == 2

            policy = WebsocketClientPolicy(first.ws_url)
            sid = policy.get_server_metadata()["safety"]["session_id"]
            policy.infer({"state": np.zeros(3, np.float32)})
            upstream.behavior = "nan"
            assert policy.infer({"state": np.zeros(3, np.float32)})["safety"]["held"] is True
            policy._ws.close()
            out = httpx.post(
                f"{first.http_url}/v1/sessions/{sid}/outcome",
                json={"success": False, "steps": 16, "coverage": 0.25},
                headers=AUTH,
            )
            assert out.status_code == 200 and out.json()["persisted"] is True
            before = _wait_for_audit(
                first.http_url, sid, {"session_start", "hold", "violation", "outcome", "session_end"}
            )
        finally:
            assert first.kill() == -9  # SIGKILL: no shutdown hook, no final flush

        second = ProxyProcess.spawn(
            ["--upstream", upstream.url, "--db", str(db), "--contract", "arm", "--log-level", "warning"],
            env=env,
            log_path=str(tmp_path / "p2.log"),
        )
        try:
            latest = httpx.get(f"{second.http_url}/v1/contracts/arm").json()
            assert latest["version"] == 2 and latest["contract"]["joint_names"] == ["x", "y", "z"]
            v1 = httpx.get(f"{second.http_url}/v1/contracts/arm", params={"version": 1}).json()
            assert Contract.from_dict(v1["contract"]) == Contract.from_dict({**contract.to_dict(), "name": "arm"})
            after = httpx.get(f"{second.http_url}/v1/audit", params={"session_id": sid}).json()["events"]
            assert after == before
            record = httpx.get(f"{second.http_url}/v1/sessions/{sid}").json()
            assert record["persisted"] is True and record["outcome"]["coverage"] == 0.25
            assert record["summary"]["holds"] == 1
            # And the restarted proxy enforces the stored contract (latest version) for a new robot.
            upstream.behavior = "compliant"
            policy = WebsocketClientPolicy(second.ws_url)
            meta = policy.get_server_metadata()["safety"]
            policy._ws.close()
            assert meta["contract"] == "arm" and meta["contract_version"] == 2
        finally:
            second.terminate()


def test_cli_proxy_feeds_the_rerun_dashboard(tmp_path) -> None:
    rrd = tmp_path / "proxy.rrd"
    with UpstreamServer(horizon=8, dim=3, behavior="oob") as upstream:
        contract = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=3, name="box")
        contract.to_json(tmp_path / "box.json")
        proc = ProxyProcess.spawn(
            ["--upstream", upstream.url, "--db", str(tmp_path / "db"), "--contract", str(tmp_path / "box.json"),
             "--rerun", "save", str(rrd), "--log-level", "warning"],
            log_path=str(tmp_path / "proxy.log"),
        )
        try:
            policy = WebsocketClientPolicy(proc.ws_url)
            for _ in range(5):
                assert policy.infer({"state": np.zeros(3, np.float32)})["actions"].max() <= 1.0
            policy._ws.close()
        finally:
            proc.terminate()  # graceful: the sink flushes the recording on shutdown
    assert rrd.is_file() and rrd.stat().st_size > 1000
