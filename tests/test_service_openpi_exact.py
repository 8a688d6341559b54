"""openpi behaviours 1-8 of issue 13, against openpi's own server code and its real clients.

The upstream is openpi's ``WebsocketPolicyServer`` (tests/vendor/openpi, unchanged source), serving a
small policy; robots are the newest openpi client (vendored: it retries refused connections) and the
PyPI openpi-client 0.1.2 one. Where it matters, the same call is made directly against the real server
and through the proxy, and the two are compared.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy as PypiClientPolicy

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.config import ProxyConfig, config_default
from safecontract.proxy.service.server import ProxyServer
from safecontract.proxy.service.transports import openpi_ws

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

VENDOR = Path(__file__).parent / "vendor" / "openpi"
D = 4
STATE_KEY = "state"
ROBOT_STATE = np.full(D, 0.25, dtype=np.float32)


def _vendored(name: str) -> Any:
    spec = importlib.util.spec_from_file_location(f"vendored_openpi_{name}", VENDOR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


openpi_server = _vendored("websocket_policy_server")
NewestClientPolicy = _vendored("websocket_client_policy").WebsocketClientPolicy


class ScriptedPolicy:
    """A BasePolicy: (H, D) zeros-ish chunks; ``sleeps[i]`` s before answer i (blocking, like a model),
    ``raise_at``: the request index that raises (openpi sends its traceback)."""

    def __init__(self, horizon: int = 10, sleeps: dict[int, float] | None = None, raise_at: int | None = None) -> None:
        self.horizon = horizon
        self.sleeps = sleeps or {}
        self.raise_at = raise_at
        self.calls = 0

    def infer(self, obs: dict) -> dict:
        i = self.calls
        self.calls += 1
        time.sleep(self.sleeps.get(i, 0.0))
        if i == self.raise_at:
            raise ValueError("policy exploded on purpose")
        return {"actions": np.full((self.horizon, D), 0.25, np.float32), "policy_timing": {"infer_ms": 1.5}}

    def reset(self) -> None:
        pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def openpi_upstream(policy: ScriptedPolicy, port: int | None = None, metadata: dict | None = None) -> Iterator[int]:
    """openpi's real WebsocketPolicyServer on 127.0.0.1:port, in a thread; yields the port."""
    port = port or free_port()
    server = openpi_server.WebsocketPolicyServer(policy, host="127.0.0.1", port=port, metadata=metadata or {})
    loop = asyncio.new_event_loop()
    task = loop.create_task(server.run())
    thread = threading.Thread(target=lambda: _run_until_cancelled(loop, task), daemon=True)
    thread.start()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
            break
        time.sleep(0.02)
    try:
        yield port
    finally:
        loop.call_soon_threadsafe(task.cancel)
        thread.join(5)


def _run_until_cancelled(loop: asyncio.AbstractEventLoop, task: asyncio.Task) -> None:
    with contextlib.suppress(asyncio.CancelledError, Exception):
        loop.run_until_complete(task)
    loop.close()


@contextlib.contextmanager
def proxy(port: int, tmp_path: Path, **overrides: Any) -> Iterator[ProxyServer]:
    cfile = tmp_path / "box.json"
    Contract.box(lower=-1.0, upper=1.0, max_delta=0.5, dim=D, name="box", state_key=STATE_KEY).to_json(cfile)
    cfg = ProxyConfig(upstream=f"ws://127.0.0.1:{port}", port=0, contract=str(cfile), db_path=tmp_path / "p.db",
                      log_level="warning", **overrides)
    with ProxyServer(cfg) as srv:
        yield srv


def obs() -> dict:
    return {STATE_KEY: ROBOT_STATE, "prompt": "hold still"}


# (1) ---------------------------------------------------------------------------------------------------


def test_robots_that_arrive_before_their_policy_server_are_served_once_it_is_up(tmp_path) -> None:
    port = free_port()
    results: dict[str, Any] = {}

    def robot(name: str, cls: type) -> None:
        try:
            policy = cls(f"ws://127.0.0.1:{proxy_port}")
            results[name] = policy.infer(obs())
        except Exception as exc:  # noqa: BLE001  (recorded, asserted below)
            results[name] = exc

    with proxy(port, tmp_path, upstream_wait=20.0) as srv:
        proxy_port = srv.port
        threads = [threading.Thread(target=robot, args=(n, c)) for n, c in
                   (("newest", NewestClientPolicy), ("pypi", PypiClientPolicy))]
        for t in threads:
            t.start()
        time.sleep(0.8)  # both robots are waiting; the policy server is still "loading"
        assert not results
        assert httpx.get(f"{srv.http_url}/readyz").status_code == 503
        with openpi_upstream(ScriptedPolicy(), port=port):
            for t in threads:
                t.join(15)
            assert httpx.get(f"{srv.http_url}/readyz").json()["ready"] is True
    for name in ("newest", "pypi"):
        assert isinstance(results[name], dict), results[name]
        assert results[name]["actions"].shape == (10, D) and "fault" not in results[name]["safety"]


def test_a_wait_that_ends_answers_openpis_error_shape(tmp_path) -> None:
    with proxy(free_port(), tmp_path, upstream_wait=0.6, upstream_connect_timeout=0.5) as srv:
        with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
            text = ws.recv(timeout=10)
            with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
                ws.recv(timeout=5)
    assert isinstance(text, str) and "upstream" in text
    assert closed.value.rcvd.code == 1011


# (2) ---------------------------------------------------------------------------------------------------


def test_a_slow_first_inference_has_its_own_deadline(tmp_path) -> None:
    policy = ScriptedPolicy(sleeps={0: 0.6, 2: 0.6})  # warm-up, then a normal one, then a slow one
    deadlines = {"upstream_timeout": 0.3, "first_upstream_timeout": 5.0}
    with openpi_upstream(policy) as port, proxy(port, tmp_path, **deadlines) as srv:
        robot = NewestClientPolicy(srv.ws_url)
        first, second, third = (robot.infer(obs()) for _ in range(3))
    assert "fault" not in first["safety"] and "fault" not in second["safety"]
    assert third["safety"]["fault"]["kind"] == "timeout"  # the per-chunk deadline still holds after warm-up
    assert config_default("first_upstream_timeout") >= 60 > config_default("upstream_timeout")


# (3) + (4) ---------------------------------------------------------------------------------------------


def test_an_upstream_error_is_a_hold_then_openpis_error_as_direct(tmp_path) -> None:
    with openpi_upstream(ScriptedPolicy(raise_at=1)) as port:
        direct = NewestClientPolicy(f"ws://127.0.0.1:{port}")
        direct.infer(obs())
        with pytest.raises(RuntimeError) as direct_err:
            direct.infer(obs())
    with openpi_upstream(ScriptedPolicy(raise_at=1)) as port, proxy(port, tmp_path) as srv:
        robot = NewestClientPolicy(srv.ws_url)
        real = robot.infer(obs())
        hold = robot.infer(obs())  # the request in flight: a safe hold
        with pytest.raises(RuntimeError) as proxied_err:
            robot.infer(obs())
    assert "policy exploded on purpose" in str(direct_err.value)
    assert str(proxied_err.value).startswith("Error in inference server:")
    assert "policy exploded on purpose" in str(proxied_err.value) and "Traceback" in str(proxied_err.value)
    assert hold["safety"]["held"] is True and hold["safety"]["fault"]["kind"] == "upstream_error"
    np.testing.assert_allclose(hold["actions"], real["actions"][-1:].repeat(len(hold["actions"]), 0))
    # (4) the hold keeps the last real answer's timing keys
    assert hold["server_timing"] == real["server_timing"] and hold["policy_timing"] == real["policy_timing"]


def test_a_rest_reset_after_the_error_hold_lets_the_robot_go_on(tmp_path) -> None:
    with openpi_upstream(ScriptedPolicy(raise_at=1)) as port, proxy(port, tmp_path, insecure_no_token=True) as srv:
        robot = NewestClientPolicy(srv.ws_url)
        robot.infer(obs())
        hold = robot.infer(obs())
        reset = httpx.post(f"{srv.http_url}/v1/sessions/{hold['safety']['session_id']}/reset")
        after = robot.infer(obs())  # the operator chose to go on: no error relayed, a fresh upstream
    assert reset.status_code == 200 and reset.json()["reconnected"] is True
    assert after["safety"]["held"] is False and "fault" not in after["safety"]


def test_hold_on_upstream_error_keeps_holding(tmp_path) -> None:
    with openpi_upstream(ScriptedPolicy(raise_at=1)) as port, proxy(port, tmp_path, hold_on_upstream_error=True) as srv:
        robot = NewestClientPolicy(srv.ws_url)
        robot.infer(obs())
        outs = [robot.infer(obs()) for _ in range(3)]
    assert [o["safety"]["hold_reason"].split(":")[0] for o in outs] == ["fault", "latched", "latched"]


# (5) ---------------------------------------------------------------------------------------------------


def test_a_first_chunk_fault_holds_for_as_long_as_the_broker_indexes(tmp_path) -> None:
    # H = 100, metadata without action_horizon, the first inference slower than its deadline
    policy = ScriptedPolicy(horizon=100, sleeps={0: 1.0})
    deadlines = {"upstream_timeout": 0.3, "first_upstream_timeout": 0.3}
    with openpi_upstream(policy) as port, proxy(port, tmp_path, **deadlines) as srv:
        broker = ActionChunkBroker(NewestClientPolicy(srv.ws_url), action_horizon=100)
        steps = [broker.infer(obs()) for _ in range(150)]  # direct: 150 steps of two chunks
    assert all(np.isfinite(s["actions"]).all() and s["actions"].shape == (D,) for s in steps)
    np.testing.assert_allclose(steps[0]["actions"], ROBOT_STATE)  # held where the robot is
    assert steps[0]["safety"]["fault"]["kind"] == "timeout"
    assert config_default("hold_horizon") >= 100


# (6) ---------------------------------------------------------------------------------------------------


def test_healthz_answers_like_the_real_server_and_readyz_reports_the_upstream(tmp_path) -> None:
    with openpi_upstream(ScriptedPolicy()) as port, proxy(port, tmp_path) as srv:
        real = httpx.get(f"http://127.0.0.1:{port}/healthz")
        ours = {m: httpx.request(m, f"{srv.http_url}/healthz") for m in ("GET", "HEAD", "POST", "PUT", "DELETE")}
        ready = httpx.get(f"{srv.http_url}/readyz")
    assert real.status_code == 200 and real.text == "OK\n"
    assert all(r.status_code == 200 for r in ours.values()) and ours["GET"].text == real.text
    assert ready.status_code == 200 and ready.json()["ready"] is True
    with proxy(free_port(), tmp_path) as srv:  # nothing listens upstream
        assert httpx.get(f"{srv.http_url}/healthz").status_code == 200  # liveness: the proxy is up
        down = httpx.get(f"{srv.http_url}/readyz")
    assert down.status_code == 503 and down.json()["ready"] is False and "127.0.0.1" not in down.text


# (7) ---------------------------------------------------------------------------------------------------


def test_an_oversized_frame_gets_openpis_error_shape(tmp_path) -> None:
    assert config_default("max_frame_bytes") >= 256 * 1024 * 1024
    with openpi_upstream(ScriptedPolicy()) as port, proxy(port, tmp_path, max_frame_bytes=1 << 20) as srv:
        with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
            msgpack_numpy.unpackb(ws.recv())
            ws.send(msgpack_numpy.packb({"image": np.zeros(3 << 19, np.uint8)}))  # 1.5 MiB
            text = ws.recv(timeout=10)
            with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
                ws.recv(timeout=5)
    assert isinstance(text, str) and "too large" in text
    assert closed.value.rcvd.code == 1011


def test_the_default_limit_serves_a_camera_stack_frame(tmp_path) -> None:
    images = {f"cam{i}": np.ones((480, 640, 3), np.uint8) for i in range(4)}  # 3.7 MB
    with openpi_upstream(ScriptedPolicy()) as port, proxy(port, tmp_path) as srv:
        out = NewestClientPolicy(srv.ws_url).infer({**obs(), **images})
    assert "fault" not in out["safety"]


# (8) ---------------------------------------------------------------------------------------------------


def test_proxy_timing_reports_the_time_added_including_encode_and_send(tmp_path, monkeypatch) -> None:
    packb = openpi_ws.wire.packb

    def slow_packb(obj: Any) -> bytes:
        if isinstance(obj, dict) and "proxy_timing" in obj:
            time.sleep(0.2)  # an encode of 200 ms: total_ms cannot see it, prev_total_ms must
        return packb(obj)

    monkeypatch.setattr(openpi_ws.wire, "packb", slow_packb)
    with openpi_upstream(ScriptedPolicy()) as port, proxy(port, tmp_path) as srv:
        robot = NewestClientPolicy(srv.ws_url)
        first = robot.infer(obs())
        t0 = time.perf_counter()
        second = robot.infer(obs())
        round_trip_ms = (time.perf_counter() - t0) * 1e3
    timing = second["proxy_timing"]
    assert "prev_total_ms" not in first["proxy_timing"]
    assert timing["added_ms"] == pytest.approx(timing["total_ms"] - timing["upstream_ms"])
    assert timing["total_ms"] < 200 <= timing["prev_total_ms"] and timing["prev_added_ms"] >= 200
    assert round_trip_ms >= 200  # the robot did wait for that encode
