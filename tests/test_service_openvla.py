"""The OpenVLA-style front door (issue 13): ``POST /act`` (json-numpy) through the same guard and sessions.

Upstream: tests/openvla_deploy_server.py, a FastAPI server written the way OpenVLA's deploy.py is, in
its own process. Robot: deploy.py's documented client, ``requests.post(url, json={...}).json()`` under
``json_numpy.patch()``, written here with the patch's own functions (``json_numpy.dumps`` / ``loads``:
the same bytes) because patching ``json`` globally would change every JSON user in this process.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import json_numpy
import numpy as np
import pytest
import requests

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.server import ProxyServer
from safecontract.proxy.service.transports.openpi_ws import OpenpiWsConfig
from safecontract.proxy.service.transports.openvla_rest import OpenvlaRestConfig

SERVER = Path(__file__).parent / "openvla_deploy_server.py"
IMAGE = np.zeros((224, 224, 3), dtype=np.uint8)
D = 7
TOKEN = "openvla-token-0123456789"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def deploy_server() -> Iterator[str]:
    port = _free_port()
    proc = subprocess.Popen([sys.executable, str(SERVER), str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "READY"
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(10)


@contextlib.contextmanager
def proxy(openvla_url: str, tmp_path: Path, **overrides) -> Iterator[ProxyServer]:
    cfile = tmp_path / "arm7.json"
    Contract.box(lower=-1.0, upper=1.0, max_delta=10.0, dim=D, name="arm7").to_json(cfile)
    doors = (OpenpiWsConfig(), OpenvlaRestConfig(upstream=openvla_url))
    cfg = ProxyConfig(upstream="ws://127.0.0.1:9", doors=doors, port=0, contract=str(cfile),
                      token=TOKEN, db_path=tmp_path / "p.db", log_level="warning", **overrides)
    with ProxyServer(cfg) as srv:
        yield srv


class Answer:
    """``requests``' response, with ``.json()`` as it reads under ``json_numpy.patch()``."""

    def __init__(self, response: requests.Response) -> None:
        self.headers = response.headers
        self.text = response.text

    def json(self):
        return json_numpy.loads(self.text)


def act(base: str, instruction: str, headers: dict | None = None, **extra) -> Answer:
    body = json_numpy.dumps({"image": IMAGE, "instruction": instruction, **extra})  # requests' json= under the patch
    r = requests.post(f"{base}/act", data=body, headers={"Content-Type": "application/json", **(headers or {})},
                      timeout=10)
    answer = Answer(r)
    answer.status_code = r.status_code
    return answer


def test_direct_and_through_the_proxy_the_client_gets_an_action_and_the_proxy_enforces_it(
        deploy_server, tmp_path) -> None:
    direct = act(deploy_server, "lunge").json()
    with proxy(deploy_server, tmp_path) as srv:
        first = act(srv.http_url, "stay", unnorm_key="bridge_orig")
        lunge = act(srv.http_url, "lunge")
        sid = lunge.headers["X-SafeContract-Session"]
        sessions = httpx.get(f"{srv.http_url}/v1/sessions").json()
    assert isinstance(direct, np.ndarray) and direct.shape == (D,) and direct[0] == 5.0
    np.testing.assert_allclose(first.json(), [0.1, 0.2, -0.1, 0.0, 0.05, -0.05, 1.0])
    assert first.headers["X-SafeContract-Held"] == "false"
    enforced = lunge.json()
    assert isinstance(enforced, np.ndarray) and enforced.shape == (D,)
    assert enforced[0] == pytest.approx(1.0) and np.all(np.abs(enforced) <= 1.0)  # clipped to the contract
    assert first.headers["X-SafeContract-Session"] == sid  # one robot, one session
    listed = {s["session_id"]: s for s in (sessions["sessions"] if isinstance(sessions, dict) else sessions)}
    assert listed[sid]["chunks"] == 2 and listed[sid]["path"] == "/act"


def test_the_double_encoded_form_is_relayed(deploy_server, tmp_path) -> None:
    body = {"encoded": json_numpy.dumps({"image": IMAGE, "instruction": "stay"})}
    with proxy(deploy_server, tmp_path) as srv:
        r = requests.post(f"{srv.http_url}/act", json=body, timeout=10)
    # deploy.py answers the double-encoded form with a JSON string; the proxy answers its json-numpy array
    assert json_numpy.loads(r.text).shape == (D,)


def test_an_upstream_failure_is_a_hold_then_deploys_own_error_answer(deploy_server, tmp_path) -> None:
    with proxy(deploy_server, tmp_path) as srv:
        ok = act(srv.http_url, "stay").json()
        hold = act(srv.http_url, "no such instruction")  # deploy.py: "error"
        after = act(srv.http_url, "stay")
    np.testing.assert_allclose(hold.json(), ok)  # the last executed action, held
    assert hold.headers["X-SafeContract-Held"] == "true" and hold.headers["X-SafeContract-Fault"] == "upstream_error"
    assert after.json() == "error"  # then what deploy.py itself answers on failure


def test_robots_must_send_the_token_when_it_is_required(deploy_server, tmp_path) -> None:
    with proxy(deploy_server, tmp_path, require_robot_token=True) as srv:
        refused = act(srv.http_url, "stay")
        served = act(srv.http_url, "stay", headers={"Authorization": f"Api-Key {TOKEN}"})
    assert refused.status_code == 401
    assert served.status_code == 200 and served.json().shape == (D,)


def test_the_chunk_event_carries_the_robots_json_numpy_body_and_the_dashboard_decodes_its_camera(
        deploy_server, tmp_path) -> None:
    from safecontract.dashboard.observation import ObservationDecoder

    with proxy(deploy_server, tmp_path) as srv:
        events = srv.service.bus.subscribe("test", kinds=["chunk"])
        act(srv.http_url, "stay")
        event = events.get(timeout=5)
    body = event.payload["observation"]
    assert body["codec"] == "json-numpy" and json_numpy.loads(body["bytes"])["instruction"] == "stay"
    frames, _ = ObservationDecoder().decode(body)
    np.testing.assert_array_equal(frames["image"], IMAGE)
