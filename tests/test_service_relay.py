"""The relay end to end: real uvicorn proxy, real openpi-client robot, real upstream fixture server."""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.server import ProxyServer

sys.path.insert(0, str(Path(__file__).parent))
from upstream_fixtures import UpstreamServer, compliant_chunk

# openpi-client 0.1.2 calls websockets' connect() without a context manager (protocols.md §1.1).
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
H, D = 10, 4
MAX_DELTA = 0.1


def box_contract() -> Contract:
    return Contract.box(lower=-1.0, upper=1.0, max_delta=MAX_DELTA, dim=D, name="box")


@contextlib.contextmanager
def running(
    upstream: UpstreamServer, tmp_path: Path, *, contract: Contract | None = None, **overrides
) -> Iterator[ProxyServer]:
    cfile = None
    if contract is not None:
        cfile = tmp_path / f"{contract.name}.json"
        contract.to_json(cfile)
    deadline = overrides.pop("upstream_timeout", 2.0)
    cfg = ProxyConfig(
        upstream=upstream.url,
        port=0,
        contract=str(cfile) if cfile else None,
        token=TOKEN,
        db_path=tmp_path / "proxy.db",
        upstream_timeout=deadline,
        # These tests time out on any request, the first too: the warm-up deadline follows (issue 13).
        first_upstream_timeout=overrides.pop("first_upstream_timeout", deadline),
        log_level="warning",
        **overrides,
    )
    with ProxyServer(cfg) as srv:
        yield srv


def robot(srv: ProxyServer, **kw) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(srv.ws_url, **kw)


def close(policy: WebsocketClientPolicy) -> None:
    policy._ws.close()


def obs(i: int = 0) -> dict:
    return {"state": np.full(D, 0.1 * i, dtype=np.float32), "prompt": "push the block"}


@pytest.fixture
def upstream() -> Iterator[UpstreamServer]:
    with UpstreamServer(horizon=H, dim=D) as up:
        yield up


# ---------------------------------------------------------------------------------- happy path


def test_metadata_is_relayed_with_a_safety_entry(upstream, tmp_path) -> None:
    upstream.metadata = {"reset_pose": [0, -1.5, 1.5, 0], "action_horizon": H}
    with running(upstream, tmp_path, contract=box_contract(), exec_steps=5, mode="scale") as srv:
        policy = robot(srv)
        meta = policy.get_server_metadata()
        close(policy)
    assert meta["reset_pose"] == [0, -1.5, 1.5, 0] and meta["action_horizon"] == H
    safety = meta["safety"]
    assert safety["contract"] == "box" and safety["mode"] == "scale" and safety["exec_steps"] == 5
    assert safety["monitor_only"] is False and "warning" not in safety
    assert len(safety["session_id"]) == 16 and safety["proxy_version"]


def test_compliant_chunks_pass_unchanged_and_observations_are_forwarded_verbatim(upstream, tmp_path) -> None:
    with running(upstream, tmp_path, contract=box_contract()) as srv:
        policy = robot(srv)
        for i in range(3):
            out = policy.infer(obs(i))
            expected = compliant_chunk(i * H, H, D, np.float32)
            assert out["actions"].dtype == np.float32
            np.testing.assert_array_equal(out["actions"], expected)
            np.testing.assert_array_equal(out["safety"]["raw_actions"], expected)
            assert out["safety"]["n_violations"] == 0 and out["safety"]["held"] is False
            assert out["safety"]["chunk"] == i
            # added_ms, and from the second request on the previous one's whole time (issue 13)
            prev = set() if i == 0 else {"prev_total_ms", "prev_added_ms"}
            assert set(out["proxy_timing"]) == {"upstream_ms", "guard_ms", "total_ms", "added_ms"} | prev
            assert out["proxy_timing"]["total_ms"] >= out["proxy_timing"]["upstream_ms"] > 0
            assert "infer_ms" in out["server_timing"] and out["policy_timing"] == {"infer_ms": 0.5}
        # Byte for byte what openpi-client sent.
        assert upstream.raw_requests[-1] == msgpack_numpy.packb(obs(2))
        sid = policy.get_server_metadata()["safety"]["session_id"]
        detail = httpx.get(f"{srv.http_url}/v1/sessions/{sid}").json()
        metrics_live = httpx.get(f"{srv.http_url}/metrics").text
        close(policy)
        deadline = time.monotonic() + 5
        while srv.service.registry.active() and time.monotonic() < deadline:
            time.sleep(0.02)
        metrics_after = httpx.get(f"{srv.http_url}/metrics").text
        ended = httpx.post(f"{srv.http_url}/v1/sessions/{sid}/reset", headers=AUTH)
        assert ended.status_code == 409 and "ended" in ended.json()["detail"]
        assert httpx.get(f"{srv.http_url}/v1/sessions/{sid}").json()["state"] == "closed"
    assert "safecontract_active_sessions 1.0" in metrics_live and "safecontract_active_sessions 0.0" in metrics_after
    assert 'safecontract_chunks_total{mode="clip"} 3.0' in metrics_live
    assert "safecontract_upstream_latency_seconds_count 3.0" in metrics_live
    assert "safecontract_proxy_overhead_seconds_count 3.0" in metrics_live
    assert detail["chunks"] == 3 and detail["faulted"] is False and detail["latest_report"]["chunk"] == 2
    assert detail["contract"] == "box" and detail["state"] == "active"


def test_float64_upstream_dtype_is_kept(tmp_path) -> None:
    with UpstreamServer(horizon=H, dim=D, dtype=np.float64, behavior="oob") as up:
        with running(up, tmp_path, contract=box_contract()) as srv:
            policy = robot(srv)
            out = policy.infer(obs())
            close(policy)
    assert out["actions"].dtype == np.float64 and out["actions"][:, 0].max() <= 1.0


@pytest.mark.parametrize("mode", ["monitor", "clip", "scale", "reject"])
@pytest.mark.parametrize("fault", ["oob", "fast"])
def test_out_of_bounds_and_too_fast_chunks_are_enforced_in_each_mode(upstream, tmp_path, mode, fault) -> None:
    with running(upstream, tmp_path, contract=box_contract(), mode=mode) as srv:
        policy = robot(srv)
        first = policy.infer(obs(0))["actions"]  # compliant: sets the carried last action
        upstream.behavior = fault
        out = policy.infer(obs(1))
        metrics = httpx.get(f"{srv.http_url}/metrics").text
        close(policy)
    raw = out["safety"]["raw_actions"]
    actions = out["actions"].astype(np.float64)
    expected_kind = "bounds" if fault == "oob" else "velocity"
    assert out["safety"]["violation_counts"].get(expected_kind, 0) > 0
    assert out["safety"]["n_violations"] == sum(out["safety"]["violation_counts"].values())
    assert f'safecontract_violations_total{{kind="{expected_kind}"}}' in metrics
    assert ('safecontract_holds_total{source="guard"} 1.0' in metrics) == (mode == "reject")
    assert out["actions"].shape == (H, D) and out["actions"].dtype == np.float32
    if mode == "monitor":
        np.testing.assert_array_equal(out["actions"], raw)
        assert out["safety"]["held"] is False
        return
    assert np.all(actions <= 1.0) and np.all(actions >= -1.0)
    path = np.vstack([first[-1:].astype(np.float64), actions])
    assert np.all(np.abs(np.diff(path, axis=0)) <= MAX_DELTA + 1e-6)
    if mode == "reject":
        assert out["safety"]["held"] is True
        np.testing.assert_array_equal(actions, np.repeat(first[-1:].astype(np.float64), H, axis=0))
    else:
        assert out["safety"]["held"] is False and out["safety"]["modified_steps"] > 0
        assert not np.array_equal(out["actions"], raw)


def test_nan_chunk_is_held_without_latching(upstream, tmp_path) -> None:
    with running(upstream, tmp_path, contract=box_contract()) as srv:
        policy = robot(srv)
        first = policy.infer(obs(0))["actions"]
        upstream.behavior = "nan"
        out = policy.infer(obs(1))
        assert np.isfinite(out["actions"]).all() and out["safety"]["held"] is True
        np.testing.assert_array_equal(out["actions"], np.repeat(first[-1:], H, axis=0))
        assert "fault" not in out["safety"]
        assert not np.isfinite(out["safety"]["raw_actions"]).all()  # the robot can record what came in
        upstream.behavior = "compliant"
        again = policy.infer(obs(2))
        close(policy)
    assert again["safety"]["held"] is False and "fault" not in again["safety"]


def test_broker_slices_every_leaf_through_the_proxy(upstream, tmp_path) -> None:
    k = 4
    upstream.stride = k
    with running(upstream, tmp_path, contract=box_contract(), exec_steps=k) as srv:
        inner = robot(srv)
        broker = ActionChunkBroker(inner, action_horizon=k)
        executed = []
        for t in range(3 * k):
            step = broker.infer(obs(t))
            assert step["actions"].shape == (D,)
            assert step["safety"]["raw_actions"].shape == (D,)
            assert isinstance(step["safety"]["monitors"], dict) and "upstream_ms" in step["proxy_timing"]
            executed.append(step["actions"])
        close(inner)
    assert len(upstream.requests) == 3
    expected = np.vstack([compliant_chunk(c * k, H, D)[:k] for c in range(3)])
    np.testing.assert_array_equal(np.vstack(executed), expected)


# ---------------------------------------------------------------------------------- watchdog


def test_upstream_timeout_holds_latches_alarms_and_reset_clears(upstream, tmp_path) -> None:
    with running(upstream, tmp_path, contract=box_contract(), upstream_timeout=0.3) as srv:
        policy = robot(srv)
        sid = policy.get_server_metadata()["safety"]["session_id"]
        first = policy.infer(obs(0))["actions"]
        upstream.behavior, upstream.delay = "slow", 1.5
        t0 = time.monotonic()
        out = policy.infer(obs(1))
        assert time.monotonic() - t0 < 1.2  # the deadline, not the upstream, decided
        fault = out["safety"]["fault"]
        assert fault["kind"] == "timeout" and fault["latched"] is True
        assert out["safety"]["held"] is True and out["safety"]["hold_reason"] == "fault:timeout"
        np.testing.assert_array_equal(out["actions"], np.repeat(first[-1:], H, axis=0))
        assert out["actions"].dtype == np.float32 and "raw_actions" not in out["safety"]

        upstream.behavior = "compliant"
        n_requests = len(upstream.requests)
        latched = policy.infer(obs(2))
        assert latched["safety"]["hold_reason"] == "latched:timeout" and latched["safety"]["fault"]["kind"] == "timeout"
        assert len(upstream.requests) == n_requests  # latched: the upstream is not contacted

        detail = httpx.get(f"{srv.http_url}/v1/sessions/{sid}").json()
        assert detail["faulted"] is True and detail["fault"]["kind"] == "timeout" and detail["alarms"] >= 1

        assert httpx.post(f"{srv.http_url}/v1/sessions/{sid}/reset").status_code == 401  # token needed
        r = httpx.post(f"{srv.http_url}/v1/sessions/{sid}/reset", headers=AUTH, timeout=10)
        assert r.status_code == 200, r.text
        assert r.json()["reconnected"] is True and r.json()["cleared_fault"]["kind"] == "timeout"
        healthy = policy.infer(obs(3))
        assert healthy["safety"]["held"] is False and "fault" not in healthy["safety"]
        assert healthy["safety"]["chunk"] == 0  # reset started a new episode
        close(policy)
        srv.service.writer.flush(5.0)
        kinds = [e["kind"] for e in httpx.get(f"{srv.http_url}/v1/audit", params={"session_id": sid}).json()["events"]]
        metrics = httpx.get(f"{srv.http_url}/metrics").text
    assert {"session_start", "fault", "alarm", "hold", "reset"} <= set(kinds)
    assert 'safecontract_faults_total{kind="timeout"} 1.0' in metrics
    assert 'safecontract_alarms_total{source="fault"} 1.0' in metrics


def test_upstream_death_mid_episode_then_reset_only_when_it_is_back(upstream, tmp_path) -> None:
    with running(upstream, tmp_path, contract=box_contract()) as srv:
        policy = robot(srv)
        sid = policy.get_server_metadata()["safety"]["session_id"]
        first = policy.infer(obs(0))["actions"]
        upstream.stop()
        out = policy.infer(obs(1))
        assert out["safety"]["fault"]["kind"] == "disconnected"
        np.testing.assert_array_equal(out["actions"], np.repeat(first[-1:], H, axis=0))
        r = httpx.post(f"{srv.http_url}/v1/sessions/{sid}/reset", headers=AUTH, timeout=10)
        assert r.status_code == 503 and "latched" in r.json()["detail"]
        assert policy.infer(obs(2))["safety"]["hold_reason"] == "latched:disconnected"
        upstream.restart()
        assert httpx.post(f"{srv.http_url}/v1/sessions/{sid}/reset", headers=AUTH, timeout=10).status_code == 200
        assert "fault" not in policy.infer(obs(3))["safety"]
        close(policy)


def test_upstream_abort_during_request_is_a_fault(upstream, tmp_path) -> None:
    with running(upstream, tmp_path, contract=box_contract()) as srv:
        policy = robot(srv)
        policy.infer(obs(0))
        upstream.behavior = "die"
        out = policy.infer(obs(1))
        close(policy)
    assert out["safety"]["fault"]["kind"] == "disconnected" and np.isfinite(out["actions"]).all()


@pytest.mark.parametrize(
    ("behavior", "kind"),
    [("garbage", "invalid_response"), ("no_actions", "invalid_response"), ("bad_actions", "invalid_response"),
     ("text_error", "upstream_error")],
)
def test_invalid_upstream_answers_are_faults_without_leaking_internals(upstream, tmp_path, behavior, kind) -> None:
    with running(upstream, tmp_path, contract=box_contract()) as srv:
        policy = robot(srv)
        policy.infer(obs(0))
        upstream.behavior = behavior
        out = policy.infer(obs(1))
        close(policy)
    fault = out["safety"]["fault"]
    assert fault["kind"] == kind and "secret" not in fault["message"] and "Traceback" not in fault["message"]
    assert out["actions"].shape == (H, D) and np.isfinite(out["actions"]).all()


# A fault on the first chunk (no executed action yet): tests/test_service_first_chunk.py (issue 12:
# it holds at the robot's observed state, or is openpi's error; it no longer invents the midpoint).


def test_proxy_answers_robot_pings_while_waiting_on_the_upstream(upstream, tmp_path) -> None:
    upstream.behavior, upstream.delay = "slow", 2.0
    with running(upstream, tmp_path, contract=box_contract(), upstream_timeout=5.0) as srv:
        with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
            msgpack_numpy.unpackb(ws.recv())
            ws.send(msgpack_numpy.packb(obs()))
            t0 = time.monotonic()
            pong = ws.ping()
            assert pong.wait(1.5), "no pong while the upstream was busy"
            pong_s = time.monotonic() - t0
            reply = msgpack_numpy.unpackb(ws.recv(timeout=5))
            assert time.monotonic() - t0 > 1.5 > pong_s
    assert "fault" not in reply["safety"]


def test_monitor_only_without_contract_warns_and_passes_chunks(upstream, tmp_path) -> None:
    upstream.behavior = "oob"
    with running(upstream, tmp_path, contract=None, mode="clip") as srv:
        policy = robot(srv)
        safety = policy.get_server_metadata()["safety"]
        out = policy.infer(obs())
        upstream.behavior = "nan"
        nan_out = policy.infer(obs())
        close(policy)
    assert safety["monitor_only"] is True and safety["mode"] == "monitor" and safety["contract"] is None
    assert "NOT" in safety["warning"] and "--contract" in safety["warning"]
    np.testing.assert_array_equal(out["actions"], out["safety"]["raw_actions"])  # nothing enforced
    assert nan_out["safety"]["held"] is True and np.isfinite(nan_out["actions"]).all()


# ---------------------------------------------------------------------------------- robot-side errors

_ND = b"__ndarray__"


def _arr(data: bytes, dtype: str, shape: list, extra: dict | None = None) -> dict:
    return {_ND: True, b"data": data, b"dtype": dtype, b"shape": shape, **(extra or {})}


def _nested(depth: int) -> list:
    value: list = [1]
    for _ in range(depth):
        value = [value]
    return value


def _frame(value) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


MALFORMED: dict[str, bytes | str] = {
    "text frame": "hello",
    "not msgpack": b"\xc1\xc1\xc1",
    "truncated": _frame({"state": _arr(b"\x00" * 16, "<f4", [4])})[:-3],
    "trailing bytes": _frame({"a": 1}) + b"\x00",
    "not a map": _frame([1, 2, 3]),
    "ext type": msgpack.packb({"a": msgpack.ExtType(1, b"x")}),
    "too deep": _frame({"a": _nested(40)}),
    "int map key": _frame({1: 2}),
    "object dtype": {"state": _arr(b"\x00" * 8, "|O", [1])},
    "complex dtype": {"state": _arr(b"\x00" * 16, "<c16", [1])},
    "extra ndarray key": {"state": _arr(b"\x00" * 4, "<f4", [1], {b"x": 1})},
    "marker not true": {"state": {_ND: 1, b"data": b"\x00" * 4, b"dtype": "<f4", b"shape": [1]}},
    "data not bin": {"state": _arr("abcd", "<f4", [1])},
    "dtype not str": {"state": _arr(b"\x00" * 4, b"<f4", [1])},
    "shape not list": {"state": _arr(b"\x00" * 4, "<f4", 1)},
    "negative dim": {"state": _arr(b"", "<f4", [-1])},
    "bool dim": {"state": _arr(b"\x00" * 4, "<f4", [True])},
    "rank too large": {"state": _arr(b"\x00" * 4, "<f4", [1] * 9)},
    "dimension too large": {"state": _arr(b"", "<f4", [1 << 27, 0])},
    "too many elements": {"state": _arr(b"", "<f4", [1 << 14, 1 << 14])},
    "buffer too short": {"state": _arr(b"\x00" * 4, "<f4", [4])},
    "buffer too long": {"state": _arr(b"\x00" * 20, "<f4", [4])},
    "bool bytes": {"state": _arr(b"\x02", "|b1", [1])},
    "bad unicode": {"state": _arr(b"\x00\xd8\x00\x00", "<U1", [1])},
    "string dtype too wide": {"state": _arr(b"\x00" * 20000, "<U5000", [1])},
    "container too long": _frame({"a": [0] * 70_000}),
    "npgeneric extra key": {"x": {b"__npgeneric__": True, b"data": 1, b"dtype": "<i4", b"shape": []}},
    "npgeneric mismatch": {"x": {b"__npgeneric__": True, b"data": "str", b"dtype": "<i4"}},
    "npgeneric out of range": {"x": {b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}},
}


def _encode_malformed(value: bytes | str | dict) -> bytes | str:
    return _frame(value) if isinstance(value, dict) else value


@pytest.fixture(scope="module")
def shared_proxy(tmp_path_factory) -> Iterator[tuple[UpstreamServer, ProxyServer]]:
    tmp = tmp_path_factory.mktemp("malformed")
    with UpstreamServer(horizon=H, dim=D) as up:
        with running(up, tmp, contract=box_contract(), max_frame_bytes=1 << 20) as srv:
            yield up, srv


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_robot_frame_closes_only_that_connection(shared_proxy, case) -> None:
    up, srv = shared_proxy
    bystander = robot(srv)  # another robot, mid-episode
    bystander.infer(obs(0))
    n_before = len(up.raw_requests)
    with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv())
        ws.send(_encode_malformed(MALFORMED[case]))
        error = ws.recv(timeout=5)
        assert isinstance(error, str) and error.startswith("invalid observation")
        assert "Traceback" not in error and len(error) < 200
        with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1011
    assert len(up.raw_requests) == n_before + 0  # never forwarded
    assert "fault" not in bystander.infer(obs(1))["safety"]  # unaffected
    close(bystander)


def test_oversized_frame_gets_the_openpi_error(shared_proxy) -> None:
    _, srv = shared_proxy
    with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
        ws.recv()
        ws.send(_frame({"img": _arr(b"\x00" * (1 << 20), "|u1", [1 << 20])}))
        assert ws.recv(timeout=5) == "invalid observation: frame too large"
        with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1011


def test_healthz_like_openpi(shared_proxy) -> None:
    _, srv = shared_proxy
    r = httpx.get(f"{srv.http_url}/healthz")
    assert r.status_code == 200 and r.text == "OK\n"


def test_websocket_accepted_on_any_path(shared_proxy) -> None:
    _, srv = shared_proxy
    policy = WebsocketClientPolicy(srv.ws_url + "/some/deep/path")
    assert "safety" in policy.get_server_metadata()
    assert policy.infer(obs())["actions"].shape == (H, D)
    close(policy)


# ---------------------------------------------------------------------------------- connection refusals


def test_robot_token_required_when_configured(upstream, tmp_path) -> None:
    with running(upstream, tmp_path, contract=box_contract(), require_robot_token=True) as srv:
        for key in (None, "wrong-token-xxxxxxxx"):
            with pytest.raises(websockets.exceptions.InvalidStatus) as err:
                robot(srv, api_key=key)
            assert err.value.response.status_code == 401
        policy = robot(srv, api_key=TOKEN)
        assert policy.infer(obs())["actions"].shape == (H, D)
        close(policy)
        metrics = httpx.get(f"{srv.http_url}/metrics").text
    assert 'safecontract_auth_failures_total{reason="missing",surface="ws"} 1.0' in metrics
    assert 'safecontract_auth_failures_total{reason="invalid",surface="ws"} 1.0' in metrics
    # the robot's token is ours: it is not passed on to the upstream
    assert len(upstream.requests) == 1


def test_unreachable_upstream_refuses_the_robot_with_503(tmp_path) -> None:
    up = UpstreamServer(horizon=H, dim=D).start()
    up.stop()  # a port that nothing listens on any more
    # upstream_wait=0: refuse at once (the default waits for a late upstream, issue 13)
    with running(up, tmp_path, contract=box_contract(), upstream_connect_timeout=1.0, upstream_wait=0) as srv:
        with pytest.raises(websockets.exceptions.InvalidStatus) as err:
            robot(srv)
        assert err.value.response.status_code == 503
        assert b"upstream" in err.value.response.body
        # What a robot reads names no internal address (issue 14): the log has the details.
        assert str(up.port).encode() not in err.value.response.body and b"127.0.0.1" not in err.value.response.body


def test_a_stored_contract_that_cannot_load_refuses_robots_with_503_not_500(upstream, tmp_path) -> None:
    from safecontract.proxy.service.store import Store

    db = tmp_path / "proxy.db"
    store = Store(db)
    store.put_contract("arm", box_contract().to_dict(), source="put")
    cfg = ProxyConfig(upstream=upstream.url, port=0, contract="arm", token=TOKEN, db_path=db, log_level="critical")
    with ProxyServer(cfg) as srv:
        close(robot(srv))  # loadable: served
        # Written around PUT (another version, or the database edited by hand): it cannot load.
        srv.service.store.put_contract("arm", {**box_contract().to_dict(), "metadata": {"monitors": {"x": 1}}})
        srv.service.store.put_contract("arm", {"schema_version": 2, "lower": "nope"})
        for _ in range(2):
            with pytest.raises(websockets.exceptions.InvalidStatus) as err:
                robot(srv)
            assert err.value.response.status_code == 503 and b"unusable" in err.value.response.body
        assert httpx.get(f"{srv.http_url}/healthz").status_code == 200
        metrics = httpx.get(f"{srv.http_url}/metrics").text
        fixed = httpx.put(f"{srv.http_url}/v1/contracts/arm", json=box_contract().to_dict(), headers=AUTH)
        assert fixed.status_code == 200
        close(robot(srv))  # served again once a loadable version is stored
    store.close()
    assert 'safecontract_rejected_connections_total{reason="contract"} 2.0' in metrics


def test_faults_sent_to_the_robot_name_no_upstream_address(upstream, tmp_path) -> None:
    with running(upstream, tmp_path, contract=box_contract()) as srv:
        policy = robot(srv)
        policy.infer(obs(0))
        upstream.behavior = "die"
        fault = policy.infer(obs(1))["safety"]["fault"]
        sid = policy.get_server_metadata()["safety"]["session_id"]
        close(policy)
        detail = httpx.get(f"{srv.http_url}/v1/sessions/{sid}").json()  # the operator still sees it
    assert fault["kind"] == "disconnected" and "upstream" not in fault
    assert str(upstream.port) not in str(fault) and detail["upstream"] == upstream.url


# ---------------------------------------------------------------------------------- stored calibrated contract, events


def test_stored_calibrated_contract_runs_every_monitor_and_feeds_subscribers(upstream, tmp_path) -> None:
    from safecontract.proxy.contract.calibrate import calibrate
    from safecontract.proxy.service.store import Store

    rng = np.random.default_rng(0)
    demos = [
        compliant_chunk(int(rng.integers(0, 500)), 80, D, np.float64) + rng.normal(0, 0.01, (80, D)) for _ in range(12)
    ]
    contract, _ = calibrate(demos, alpha=0.05, seed=0, name="cal")
    db = tmp_path / "proxy.db"
    store = Store(db)
    store.put_contract("cal", contract.to_dict(), source="calibrate")
    store.close()
    cfg = ProxyConfig(upstream=upstream.url, port=0, contract="cal", token=TOKEN, db_path=db, exec_steps=5,
                      log_level="warning")
    with ProxyServer(cfg) as srv:
        dashboard = srv.service.bus.subscribe("dashboard-test", maxsize=1000)
        policy = robot(srv)
        meta = policy.get_server_metadata()["safety"]
        outs = [policy.infer(obs(i)) for i in range(3)]
        outs.append(policy.infer({**obs(3), "reset": True}))  # in-band episode start
        listing = httpx.get(f"{srv.http_url}/v1/sessions", params={"state": "active"}).json()["sessions"]
        close(policy)
        deadline = time.monotonic() + 5
        events = []
        while time.monotonic() < deadline and not any(e.kind == "session_end" for e in events):
            events += dashboard.get_batch(100, timeout=0.1)
    assert meta["contract"] == "cal" and meta["contract_version"] == 1
    # The robot's response carries enforcement for this chunk and monitoring through the previous
    # one (monitoring runs after the send); the events carry the complete report.
    report = outs[0]["safety"]
    assert report["p_values"] == [] and report["observed_through_chunk"] == -1 and report["monitors"] == {}
    second = outs[1]["safety"]
    assert second["observed_through_chunk"] == 0 and second["monitors"]
    assert second["detector"]["kind"] == "episode_cusum"  # a calibrated v2 contract carries its episode alarm
    assert outs[2]["safety"]["chunk"] == 2 and outs[3]["safety"]["chunk"] == 0  # "reset": True restarted the episode
    assert [s["session_id"] for s in listing] == [meta["session_id"]]
    assert listing[0]["chunks"] == 4 and listing[0]["episode"] == 1
    chunk_events = [e for e in events if e.kind == "chunk"]
    assert [e.kind for e in events][0] == "session_start" and len(chunk_events) == 4
    bounds = events[0].payload["contract_bounds"]
    np.testing.assert_array_equal(bounds["lower"], contract.lower)
    np.testing.assert_array_equal(bounds["upper"], contract.upper)
    first = chunk_events[0].payload
    assert first["raw"].shape == (H, D) and first["enforced"].shape == (H, D) and first["report"]["chunk"] == 0
    assert len(first["report"]["p_values"]) == 5 and all(0 < p <= 1 for p in first["report"]["p_values"])  # K = 5
    assert first["report"]["monitors"] and first["report"]["observed_through_chunk"] == 0
    # added_ms: issue 13
    assert set(first["proxy_timing"]) == {"upstream_ms", "guard_ms", "total_ms", "added_ms", "observe_ms"}
    assert first["fault"] is None
    end = next(e for e in events if e.kind == "session_end").payload
    assert end["chunks"] == 4 and end["faulted"] is False


def test_cli_refuses_a_missing_contract_file(tmp_path) -> None:
    import subprocess

    r = subprocess.run(
        [sys.executable, "-m", "safecontract", "proxy", "--upstream", "ws://127.0.0.1:9", "--contract",
         str(tmp_path / "nope.json"), "--db", str(tmp_path / "db"), "--port", "0"],
        capture_output=True, text=True, timeout=60, check=False,
    )
    assert r.returncode == 2 and "no such contract file" in r.stderr


def test_a_contract_name_not_stored_yet_refuses_robots_until_it_is_stored(upstream, tmp_path) -> None:
    import httpx

    cfg = ProxyConfig(upstream=upstream.url, port=0, contract="later", token=TOKEN,
                      db_path=tmp_path / "proxy.db", log_level="warning")
    with ProxyServer(cfg) as srv:
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            robot(srv)
        assert refused.value.response.status_code == 503  # never unbounded while the contract is missing
        body = box_contract().to_dict()
        r = httpx.put(f"{srv.http_url}/v1/contracts/later", json=body, headers=AUTH, timeout=10)
        assert r.status_code in (200, 201), r.text
        policy = robot(srv)
        assert policy.get_server_metadata()["safety"]["contract"] == "later"
        out = policy.infer(obs())
        assert np.all(np.abs(out["actions"]) <= 1.0)
        close(policy)


def test_the_robot_path_is_forwarded_to_the_upstream(tmp_path) -> None:
    from safecontract.sim_server.policies import make_policy
    from safecontract.sim_server.policy_server import PolicyServerThread

    def sine():
        return make_policy("sine", horizon=H, action_dim=D)

    def hold():
        return make_policy("hold", horizon=H, action_dim=D)

    with PolicyServerThread(sine, routes={"/held": hold, "/a+b:c=1": hold}) as ps:
        cfg = ProxyConfig(upstream=ps.url, port=0, token=TOKEN, db_path=tmp_path / "proxy.db", log_level="warning")
        with ProxyServer(cfg) as srv:
            for path, name in (("", "sine"), ("/held", "hold"), ("/a+b:c=1", "hold")):
                policy = WebsocketClientPolicy(srv.ws_url + path)
                assert policy.get_server_metadata()["policy"] == name, path
                close(policy)


def test_monitor_only_fault_before_any_chunk_is_an_openpi_error(upstream, tmp_path) -> None:
    # Without a contract and before any chunk the guard knows no action dimension: no hold exists,
    # so the robot gets openpi's error (text frame + 1011) instead of invented actions.
    upstream.behavior, upstream.delay = "slow", 1.0
    with running(upstream, tmp_path, contract=None, upstream_timeout=0.2) as srv:
        policy = robot(srv)
        with pytest.raises(RuntimeError, match="Error in inference server") as err:
            policy.infer(obs())
        assert "no safe hold" in str(err.value) and "Traceback" not in str(err.value)
        with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
            policy._ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1011


def test_plugins_attach_to_the_bus_and_are_stopped(upstream, tmp_path) -> None:
    seen: dict = {}

    def plugin(service):
        seen["sub"] = service.bus.subscribe("plugin", kinds=["session_start", "session_end"])
        return lambda: seen.setdefault("stopped", True)

    cfg = ProxyConfig(upstream=upstream.url, port=0, db_path=tmp_path / "db", log_level="warning")
    with ProxyServer(cfg, plugins=[plugin]) as srv:
        close(robot(srv))
        kinds = [e.kind for e in (seen["sub"].get(5.0), seen["sub"].get(5.0))]
        assert "stopped" not in seen
    assert kinds == ["session_start", "session_end"] and seen["stopped"] is True


# ---------------------------------------------------------------------------------- large frames


def test_large_frames_are_read_in_pieces_and_forwarded_verbatim(upstream, tmp_path) -> None:
    """Frames on both sides of ws_large_frames.PIECE_BYTES (read and unmasked piece by piece) and of
    the 2 MiB fragmenting threshold towards the upstream, at odd sizes: the upstream gets the exact
    bytes, and a frame after a large one is still parsed right."""
    from safecontract.proxy.service.ws_large_frames import PIECE_BYTES

    with running(upstream, tmp_path, contract=box_contract()) as srv:
        with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
            msgpack_numpy.unpackb(ws.recv())
            for i, extra in enumerate((PIECE_BYTES - 3, PIECE_BYTES + 5, 3 * PIECE_BYTES + 1, 10, 5 * PIECE_BYTES)):
                frame = msgpack_numpy.packb({**obs(i), "image": np.arange(extra, dtype=np.uint64).astype(np.uint8)})
                ws.send(frame)
                answer = msgpack_numpy.unpackb(ws.recv(timeout=20))
                assert "fault" not in answer["safety"] and answer["actions"].shape == (H, D)
                assert upstream.raw_requests[-1] == frame
