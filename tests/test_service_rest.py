"""REST API of the proxy on a real uvicorn server: contracts, calibration, selection, sessions, auth, 4xx."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.server import ProxyServer
from safecontract.wire import msgpack_numpy as wire

TOKEN = "rest-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DATA = Path(__file__).resolve().parents[1] / "data" / "paper_table1"
JSON_TYPE = {"Content-Type": "application/json"}


def contract_body(dim: int = 3, **kw) -> dict:
    return Contract.box(lower=-1.0, upper=1.0, max_delta=0.2, dim=dim, **kw).to_dict()


def demo_episodes(n: int = 12, t: int = 60, d: int = 3, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        steps = rng.normal(0.0, 0.02, size=(t, d))
        eps.append(np.cumsum(steps, axis=0) + rng.normal(0, 0.1, size=d))
    return eps


@pytest.fixture(scope="module")
def srv(tmp_path_factory) -> Iterator[ProxyServer]:
    tmp = tmp_path_factory.mktemp("rest")
    cfg = ProxyConfig(upstream="ws://127.0.0.1:9", port=0, token=TOKEN, db_path=tmp / "db.sqlite", log_level="warning")
    with ProxyServer(cfg) as server:
        yield server


@pytest.fixture(scope="module")
def http(srv) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=srv.http_url, timeout=30) as client:
        yield client


# ---------------------------------------------------------------------------------- contracts


def test_contract_put_get_versions_delete(http) -> None:
    r = http.put("/v1/contracts/arm-1", json=contract_body(), headers=AUTH)
    assert r.status_code == 200 and r.json()["version"] == 1
    body2 = contract_body(joint_names=["a", "b", "c"])
    assert http.put("/v1/contracts/arm-1", json=body2, headers=AUTH).json()["version"] == 2
    latest = http.get("/v1/contracts/arm-1").json()
    assert latest["version"] == 2 and latest["contract"]["joint_names"] == ["a", "b", "c"]
    assert latest["contract"]["name"] == "arm-1"  # the URL names it
    v1 = http.get("/v1/contracts/arm-1", params={"version": 1}).json()
    assert v1["version"] == 1 and v1["contract"]["joint_names"] is None
    assert Contract.from_dict(v1["contract"]).dim == 3
    versions = http.get("/v1/contracts/arm-1/versions").json()["versions"]
    assert [v["version"] for v in versions] == [1, 2] and {v["source"] for v in versions} == {"put"}
    assert any(c["name"] == "arm-1" and c["version"] == 2 for c in http.get("/v1/contracts").json()["contracts"])
    assert http.get("/v1/contracts/arm-1", params={"version": 9}).status_code == 404
    assert http.delete("/v1/contracts/arm-1", headers=AUTH).status_code == 204
    assert http.get("/v1/contracts/arm-1").status_code == 404
    assert http.get("/v1/contracts/arm-1/versions").status_code == 404
    assert http.delete("/v1/contracts/arm-1", headers=AUTH).status_code == 404


@pytest.mark.parametrize(
    ("content", "headers", "fragment"),
    [
        (b"{not json", {"Content-Type": "application/json"}, "json"),
        (b"[1, 2]", {"Content-Type": "application/json"}, ""),
        (json.dumps({"schema_version": 1, "lower": [0, 0], "upper": [1]}).encode(), JSON_TYPE, "invalid contract"),
        (json.dumps({"schema_version": 1, "lower": [1], "upper": [0], "max_delta": [1]}).encode(), JSON_TYPE,
         "lower > upper"),
        (json.dumps({"schema_version": 7, "lower": [0], "upper": [1], "max_delta": [1]}).encode(), JSON_TYPE,
         "schema_version"),
        (json.dumps({**contract_body(), "max_acel": [1, 1, 1]}).encode(), JSON_TYPE, "unknown contract keys"),
        (json.dumps({**contract_body(), "joint_names": 5}).encode(), JSON_TYPE, "invalid contract"),
    ],
)
def test_put_contract_rejects_bad_bodies_with_422(http, content, headers, fragment) -> None:
    r = http.put("/v1/contracts/bad", content=content, headers={**AUTH, **headers})
    assert r.status_code == 422, r.text
    assert fragment.lower() in json.dumps(r.json()).lower()


def test_bad_names_and_params_are_4xx(http) -> None:
    assert http.put("/v1/contracts/bad name!", json=contract_body(), headers=AUTH).status_code == 422
    assert http.get("/v1/contracts/x", params={"version": 0}).status_code == 422
    assert http.get("/v1/contracts/x", params={"version": "two"}).status_code == 422
    assert http.get("/v1/sessions", params={"state": "weird"}).status_code == 422
    assert http.get("/v1/audit", params={"limit": 0}).status_code == 422
    assert http.get("/v1/sessions/nope").status_code == 404


# ---------------------------------------------------------------------------------- calibration


def test_calibrate_from_json_stores_a_new_version(http) -> None:
    eps = demo_episodes()
    body = {"episodes": [{"actions": e.tolist()} for e in eps], "alpha": 0.1, "seed": 3}
    r = http.post("/v1/contracts/cal-json/calibrate", json=body, headers=AUTH)
    assert r.status_code == 200, r.text
    out = r.json()
    c = Contract.from_dict(out["contract"])
    assert c.dim == 3 and c.name == "cal-json" and out["version"] == 1
    assert out["report"]["alpha"] == 0.1 and isinstance(out["table"], str)
    assert "conformal" in out["contract"]["soft"]  # schema v2: the scorer lives in the soft tier
    assert http.get("/v1/contracts/cal-json/versions").json()["versions"][0]["source"] == "calibrate"


def test_calibrate_accepts_record_demos_files_and_stores_monitor_thresholds(http, tmp_path) -> None:
    # `safecontract record-demos --out x.json` writes extra keys per episode (seed, success, ...).
    from safecontract.lab.demos import save_demos

    eps = demo_episodes(seed=9)
    records = [{"seed": i, "success": True, "steps": len(e)} for i, e in enumerate(eps)]
    path = save_demos(tmp_path / "demos.json", eps, records)
    r = http.post("/v1/contracts/from-file/calibrate", content=path.read_bytes(),
                  headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 200, r.text
    metadata = r.json()["contract"]["metadata"]
    assert "monitors" in metadata and metadata["monitors"]["max_delta"] is not None  # thresholds from the demos


def test_calibrate_from_msgpack_numpy(http) -> None:
    eps = demo_episodes(d=2, seed=5)
    body = {"episodes": [e.astype(np.float32) for e in eps], "envelope": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0]}}
    r = http.post(
        "/v1/contracts/cal-mp/calibrate",
        content=wire.packb(body),
        headers={**AUTH, "Content-Type": "application/msgpack"},
    )
    assert r.status_code == 200, r.text
    c = Contract.from_dict(r.json()["contract"])
    assert c.dim == 2 and np.all(c.lower >= -3.0) and np.all(c.upper <= 3.0)


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        ({}, "episodes"),
        ({"episodes": []}, "episodes"),
        ({"episodes": [{"actions": [[0.0, 1.0], [0.0]]}]}, "rectangular"),
        ({"episodes": [{"actions": [[0.0, 1.0]]}]}, "T >= 2"),
        ({"episodes": [{"actions": [[0.0, "x"], [1.0, 2.0]]}]}, "episodes[0]"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}, {"actions": [[0.0], [1.0]]}]}, "action dims"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "alpha": 1.5}, "alpha"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "alpha": True}, "alpha"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "seed": -1}, "seed"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "envelope": {"lower": [0.0]}}, "envelope"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "envelope": {"lower": [1, 1], "upper": [0, 0]}},
         "envelope"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "bogus": 1}, "unknown keys"),
        ({"episodes": [{"states": [[0.0]]}]}, "episodes[0]"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "beta": 0.0}, "beta"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "beta": 1.0}, "beta"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "beta": True}, "beta"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "beta": "0.1"}, "beta"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "state_key": ""}, "state_key"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "state_key": 5}, "state_key"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "state_key": "obs\nstate"}, "state_key"),
        ({"episodes": [{"actions": [[0.0, 1.0], [1.0, 2.0]]}], "state_key": "k" * 257}, "state_key"),
    ],
)
def test_calibrate_validation_is_422(http, body, fragment) -> None:
    r = http.post("/v1/contracts/cal-bad/calibrate", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    assert fragment in r.json()["detail"]


@pytest.mark.parametrize("as_msgpack", [False, True], ids=["json", "msgpack"])
def test_calibrate_passes_beta_and_state_key_to_the_contract(http, as_msgpack) -> None:
    eps = demo_episodes(n=20, seed=11)
    body = {"episodes": eps if as_msgpack else [{"actions": e.tolist()} for e in eps],
            "beta": 0.1, "state_key": "observation.state"}
    if as_msgpack:
        r = http.post("/v1/contracts/cal-beta/calibrate", content=wire.packb(body),
                      headers={**AUTH, "Content-Type": "application/msgpack"})
    else:
        r = http.post("/v1/contracts/cal-beta/calibrate", json=body, headers=AUTH)
    assert r.status_code == 200, r.text
    stored = http.get("/v1/contracts/cal-beta").json()["contract"]
    for contract in (r.json()["contract"], stored):
        assert contract["state_key"] == "observation.state"
        assert contract["alarm"]["beta"] == 0.1
    assert Contract.from_dict(stored).state_key == "observation.state"


def test_calibrate_rejects_nan_unsupported_type_and_bad_msgpack(http) -> None:
    r = http.post("/v1/contracts/c/calibrate", content=b'{"episodes": [{"actions": [[NaN, 1], [1, 2]]}]}',
                  headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422 and "NaN" in r.json()["detail"]
    r = http.post("/v1/contracts/c/calibrate", content=b"x", headers={**AUTH, "Content-Type": "text/csv"})
    assert r.status_code == 415
    r = http.post("/v1/contracts/c/calibrate", content=b"\xc1", headers={**AUTH, "Content-Type": "application/msgpack"})
    assert r.status_code == 422 and "msgpack" in r.json()["detail"]
    assert http.get("/v1/contracts/c").status_code == 404  # nothing stored by failed calls


# ---------------------------------------------------------------------------------- monitor selection


def test_select_monitors_on_the_paper_data(http) -> None:
    body = json.loads((DATA / "act_aloha.json").read_text())
    body["bootstrap"] = {"resamples": 200, "seed": 0}
    r = http.post("/v1/monitors/select", json=body, headers=AUTH)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["n_success"] + out["n_failure"] == len(body["episodes"]) and out["ranking"]


def test_select_monitors_value_error_is_422(http) -> None:
    r = http.post("/v1/monitors/select", json={"episodes": [{"success": True, "metrics": {"x": 1}}]}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"]
    r = http.post("/v1/monitors/select", json={"nope": 1}, headers=AUTH)
    assert r.status_code == 422


# ---------------------------------------------------------------------------------- auth


def test_mutating_endpoints_need_the_token(http) -> None:
    calls = [
        ("PUT", "/v1/contracts/z", contract_body()),
        ("DELETE", "/v1/contracts/z", None),
        ("POST", "/v1/contracts/z/calibrate", {"episodes": []}),
        ("POST", "/v1/monitors/select", {}),
        ("POST", "/v1/sessions/abc/reset", None),
        ("POST", "/v1/sessions/abc/outcome", {"success": True, "steps": 1}),
    ]
    before = _auth_failures(http)
    for method, path, body in calls:
        for headers in ({}, {"Authorization": "Bearer wrong-token-000"}, {"Authorization": "Basic x"}):
            r = http.request(method, path, json=body, headers=headers)
            assert r.status_code == 401, (method, path, headers, r.text)
            assert r.headers["www-authenticate"].startswith("Bearer")
    r = http.put("/v1/contracts/z", json=contract_body(), headers={"Authorization": f"Api-Key {TOKEN}"})
    assert r.status_code == 200
    assert _auth_failures(http) - before == 3 * len(calls)


def _auth_failures(http: httpx.Client) -> float:
    total = 0.0
    for line in http.get("/metrics").text.splitlines():
        if line.startswith("safecontract_auth_failures_total{") and 'surface="rest"' in line:
            total += float(line.rsplit(" ", 1)[1])
    return total


@pytest.mark.parametrize("insecure", [False, True])
def test_without_a_configured_token(tmp_path, insecure) -> None:
    cfg = ProxyConfig(upstream="ws://127.0.0.1:9", port=0, db_path=tmp_path / "db", insecure_no_token=insecure,
                      log_level="warning")
    with ProxyServer(cfg) as server:
        r = httpx.put(f"{server.http_url}/v1/contracts/open", json=contract_body())
        assert httpx.get(f"{server.http_url}/v1/contracts").status_code == 200
    if insecure:
        assert r.status_code == 200
    else:
        assert r.status_code == 403 and "--token" in r.json()["detail"] and "SAFECONTRACT_TOKEN" in r.json()["detail"]


# ---------------------------------------------------------------------------------- misc


def test_outcome_validation_and_unknown_session(http) -> None:
    assert http.post("/v1/sessions/none/outcome", json={"success": True, "steps": 3}, headers=AUTH).status_code == 404
    for bad in ({"success": "yes", "steps": 3}, {"success": True, "steps": -1}, {"success": True, "steps": 1.5},
                {"success": True, "steps": 3, "coverage": 2.0}, {"success": True},
                {"success": True, "steps": 1, "x": 0}):
        r = http.post("/v1/sessions/none/outcome", json=bad, headers=AUTH)
        assert r.status_code == 422, (bad, r.text)


def test_health_metrics_and_docs(http) -> None:
    assert http.get("/healthz").text == "OK\n"
    m = http.get("/metrics")
    assert m.status_code == 200 and m.headers["content-type"].startswith("text/plain")
    for name in ("safecontract_chunks_total", "safecontract_active_sessions", "safecontract_upstream_latency_seconds",
                 "safecontract_proxy_overhead_seconds", "safecontract_event_drops_total"):
        assert name in m.text
    assert http.get("/docs").status_code == 200
    spec = http.get("/openapi.json").json()
    assert "/v1/contracts/{name}/calibrate" in spec["paths"] and "/v1/sessions/{session_id}/outcome" in spec["paths"]
    assert "application/msgpack" in spec["paths"]["/v1/contracts/{name}/calibrate"]["post"]["requestBody"]["content"]


# ---------------------------------------------------------------------------------- hardening (issue 14)


def test_put_validates_with_the_loader_robots_use(http) -> None:
    # Contract.from_dict accepts these; the guard a robot session builds does not: never stored.
    for metadata in ({"monitors": {"x": 1}}, {"monitors": "fast"}, {"monitors": {"stall_window": -3}}):
        r = http.put("/v1/contracts/unloadable", json={**contract_body(), "metadata": metadata}, headers=AUTH)
        assert r.status_code == 422 and r.json()["detail"].startswith("invalid contract"), (metadata, r.text)
    assert http.get("/v1/contracts/unloadable").status_code == 404


@pytest.mark.parametrize("url", [f"/v1/audit?after={2**63}", "/v1/audit?after=-1", f"/v1/contracts/x?version={2**63}",
                                 "/v1/contracts/x?version=1e20", "/v1/audit?session_id=" + "s" * 200,
                                 "/v1/sessions/" + "s" * 200])
def test_out_of_range_parameters_are_422_not_500(http, url) -> None:
    assert http.get(url).status_code == 422


@pytest.mark.parametrize(("method", "path"), [("PUT", "/v1/contracts/deep"), ("POST", "/v1/monitors/select"),
                                              ("POST", "/v1/contracts/deep/calibrate"),
                                              ("POST", "/v1/sessions/abc/outcome")])
def test_deeply_nested_json_is_422(http, method, path) -> None:
    for depth in (100_000, 70):  # past json's recursion limit, and past the proxy's 64
        body = b'{"a": ' + b"[" * depth + b"]" * depth + b"}"
        r = http.request(method, path, content=body, headers={**AUTH, **JSON_TYPE})
        if len(body) > 64 * 1024 and path.endswith("/outcome"):  # over that endpoint's body limit first
            assert r.status_code == 413
            continue
        assert r.status_code == 422 and "nested" in r.json()["detail"], (depth, r.text[:200])


def test_body_limits_are_413_naming_the_limit(tmp_path) -> None:
    cfg = ProxyConfig(upstream="ws://127.0.0.1:9", port=0, token=TOKEN, db_path=tmp_path / "db",
                      max_contract_bytes=2048, max_small_body_bytes=100, log_level="warning")
    with ProxyServer(cfg) as server, httpx.Client(base_url=server.http_url, timeout=30) as client:
        r = client.put("/v1/contracts/big", content=json.dumps({**contract_body(), "metadata": {"x": "y" * 3000}}),
                       headers={**AUTH, **JSON_TYPE})
        assert r.status_code == 413 and "limit of 2048 bytes" in r.json()["detail"]
        assert r.headers["connection"] == "close"

        def chunked():  # no Content-Length: the limit applies while the body arrives
            yield b'{"success": true, "steps": 1, "coverage": null, "pad": "'
            yield b"x" * 200
            yield b'"}'

        r = client.post("/v1/sessions/abc/outcome", content=chunked(), headers={**AUTH, **JSON_TYPE})
        assert r.status_code == 413 and "limit of 100 bytes" in r.json()["detail"]
        assert len(json.dumps(contract_body())) < 2048
        assert client.put("/v1/contracts/ok", json=contract_body(), headers=AUTH).status_code == 200


@pytest.mark.slow  # starts the job process (a fresh interpreter): ~3 s
def test_a_large_put_is_parsed_and_validated_in_the_job_process(http) -> None:
    body = {**contract_body(), "metadata": {"notes": ["a calibration note"] * 20_000}}  # ~400 kB > 256 kB inline
    assert len(json.dumps(body)) > 256 * 1024
    r = http.put("/v1/contracts/large", json=body, headers=AUTH)
    assert r.status_code == 200, r.text[:300]
    assert http.get("/v1/contracts/large").json()["contract"]["metadata"]["notes"][-1] == "a calibration note"
    bad = {**body, "lower": [0.0, 0.0, 0.0], "upper": [-1.0, -1.0, -1.0]}
    r = http.put("/v1/contracts/large", json=bad, headers=AUTH)
    assert r.status_code == 422 and "invalid contract" in r.json()["detail"]
