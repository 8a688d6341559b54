"""The alarm calibrated on a policy's own rollouts: calibration (cross-fitted families, conformal thresholds),
the guard raising it (numpy and compiled backends), the CLI from run folders, and the REST call on a real server.

The world: a 2-D point that moves ``gain`` of the way to each executed target; the policy aims ahead of it
along a fixed heading. A stiffer world (another gain) answers the same actions differently: what the dynamics
residual sees and the demonstration-calibrated alarm cannot.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from safecontract.proxy.alarm.detectors import DetectorConfig
from safecontract.proxy.alarm.policy_alarm import (
    KIND,
    METADATA_KEY,
    PolicyAlarm,
    calibrate_policy_alarm,
    with_policy_alarm,
)
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.monitors.base import ChunkView
from safecontract.proxy.monitors.config import MonitorConfig

K, CHUNKS = 4, 16
KEYS = ["observation.state"]
CFG = MonitorConfig()


def _rollout(rng: np.random.Generator, gain: float) -> tuple[list[ChunkView], list[np.ndarray]]:
    """(the ChunkViews the proxy sees, the raw chunks) of one episode."""
    s = rng.uniform(100, 400, size=2)
    v = rng.uniform(3, 5) * np.array([np.cos(a := rng.uniform(0, 0.3)), np.sin(a)])
    views, raws, prev = [], [], None
    for c in range(CHUNKS):
        raw = s + v * np.arange(1, K + 1)[:, None] + rng.normal(0, 0.3, size=(K, 2))
        views.append(ChunkView(raw, raw, prev, 0 if prev is None else K, s.copy(), c * K, c, None,
                               {"observation.state": s.copy()}))
        raws.append(raw)
        prev = raw
        for a in raw:
            s = s + gain * (a - s)
    return views, raws


def _rollouts(seed: int, n: int, gain: float) -> list[tuple[list[ChunkView], list[np.ndarray]]]:
    rng = np.random.default_rng(seed)
    return [_rollout(rng, gain) for _ in range(n)]


def _contract() -> Contract:
    return Contract.box([0.0, 0.0], [1e4, 1e4], 1e3, state_key="observation.state")


def _calibrated(n: int = 40, beta: float = 0.1) -> tuple[Contract, PolicyAlarm]:
    eps = _rollouts(0, n, 0.5)
    alarm, params = calibrate_policy_alarm([v for v, _ in eps], [i % 2 == 0 for i in range(n)], [CHUNKS * K] * n,
                                           CFG, 2, KEYS, beta=beta, policy="point-follower")
    return with_policy_alarm(_contract(), alarm, params), alarm


def _alarms(guard: SafetyGuard, episodes: list[tuple[list[ChunkView], list[np.ndarray]]]) -> list[bool]:
    out = []
    for views, raws in episodes:
        guard.reset()
        fired = False
        for v, raw in zip(views, raws, strict=True):
            _, report = guard.step(raw, current_state=v.state, observation=v.observation)
            fired |= report.alarm
        out.append(fired)
    return out


def test_calibration_carries_every_threshold_and_what_it_rests_on() -> None:
    contract, alarm = _calibrated()
    stored = contract.metadata[METADATA_KEY]
    assert stored["kind"] == KIND and stored["monitor"] == "dynamics_residual" and stored["policy"] == "point-follower"
    assert stored["calibrated_on"] == "successes" and stored["n_episodes"] == 20 and stored["n_successes"] == 20
    assert stored["rank"] == 19 and stored["folds"] == 5 and stored["observation_keys"] == KEYS
    assert set(stored["thresholds"]) >= {"dynamics_residual", "observation_novelty", "jerk_rms"}
    assert stored["threshold"] == pytest.approx(alarm.threshold)
    assert {"observation_novelty", "dynamics_consistency"} <= set(contract.metadata["monitor_params"])
    # a stored contract comes back the same (JSON round trip)
    back = Contract.from_json(contract.to_json())
    assert PolicyAlarm.from_dict(back.metadata[METADATA_KEY]).threshold == alarm.threshold


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_the_guard_raises_the_policy_alarm_where_the_world_changed(backend: str) -> None:
    contract, alarm = _calibrated()
    guard = SafetyGuard(contract, "monitor", executed_steps=K, backend=backend)
    assert guard.observation_keys == ("observation.state",)
    assert guard.detector_config.kind is None and guard.summary()["detector"]["kind"] == KIND
    nominal = _alarms(guard, _rollouts(1, 30, 0.5))
    stiffer = _alarms(guard, _rollouts(1, 30, 0.9))     # the same seeds: the same policy, another world
    assert sum(stiffer) >= 27                            # loud when the world answers differently
    assert sum(nominal) <= 8                             # quiet in its own (beta = 0.1 on 30: 3 expected)
    state = guard.summary()["detector"]
    assert state["statistics"][KIND]["monitor"] == "dynamics_residual"
    assert state["statistics"][KIND]["threshold"] == pytest.approx(alarm.threshold)
    assert "episode_cusum" in state["statistics"] or "bernoulli_llr_cusum" in state["statistics"]  # still reported


def test_the_alarm_fires_once_per_episode_and_another_kind_can_still_be_chosen() -> None:
    contract, _ = _calibrated()
    views, raws = _rollouts(2, 1, 0.9)[0]
    guard = SafetyGuard(contract, "monitor", executed_steps=K, backend="numpy")
    fired = [guard.step(r, current_state=v.state, observation=v.observation)[1].alarm for v, r in zip(views, raws,
                                                                                                   strict=True)]
    assert sum(fired) == 1
    other = SafetyGuard(contract, "monitor", executed_steps=K, backend="numpy",
                        detector=DetectorConfig(kind="bernoulli_llr_cusum"))
    assert other.summary()["detector"]["kind"] == "bernoulli_llr_cusum"
    with pytest.raises(ValueError, match="needs a contract with a policy alarm"):
        SafetyGuard(_contract(), "monitor", detector=DetectorConfig(kind=KIND))


def test_bad_inputs_are_refused() -> None:
    eps = _rollouts(3, 10, 0.5)
    views = [v for v, _ in eps]
    with pytest.raises(ValueError, match="unknown monitor"):
        calibrate_policy_alarm(views, [True] * 10, [64] * 10, CFG, 2, KEYS, monitor="no_such_metric")
    with pytest.raises(ValueError, match="at least 5 episodes"):
        calibrate_policy_alarm(views[:3], [True] * 3, [64] * 3, CFG, 2, KEYS)
    with pytest.raises(ValueError, match="needs observations"):
        calibrate_policy_alarm(views, [True] * 10, [64] * 10, CFG, 2, [])
    _, alarm = _calibrated(n=20)
    bad = {**alarm.to_dict(), "monitor": "nope"}
    with pytest.raises(ValueError, match="no calibrated threshold"):
        PolicyAlarm.from_dict(bad)
    with pytest.raises(ValueError, match="malformed"):
        PolicyAlarm.from_dict({"monitor": "dynamics_residual"})


def _write_run(run_dir: Path, episodes: list[tuple[list[ChunkView], list[np.ndarray]]], successes: list[bool],
               policy: str = "point-follower", shift: str | None = None) -> None:
    (run_dir / "episodes").mkdir(parents=True)
    with (run_dir / "episodes.jsonl").open("w") as f:
        for i, ((views, raws), ok) in enumerate(zip(episodes, successes, strict=True)):
            acts = np.vstack(raws)
            states = np.vstack([np.tile(v.state, (K, 1)) for v in views])   # the state at each chunk's start
            np.savez(run_dir / "episodes" / f"{i:05d}.npz", raw_actions=acts, executed_actions=acts,
                     chunk_start=np.arange(acts.shape[0]) % K == 0, **{"obs_observation.state": states})
            f.write(json.dumps({"index": i, "seed": i, "success": ok, "steps": int(acts.shape[0]), "shift": shift,
                                "server_policy": policy}) + "\n")


def test_cli_calibrates_from_run_folders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from safecontract.cli import main as cli_main

    _contract().to_json(tmp_path / "c.json")
    _write_run(tmp_path / "a", _rollouts(0, 30, 0.5), [i % 3 == 0 for i in range(30)])
    _write_run(tmp_path / "b", _rollouts(5, 4, 0.9), [False] * 4, shift="damping=0.5")   # left out: shifted
    out = tmp_path / "out.json"
    assert cli_main(["calibrate-policy", str(tmp_path / "c.json"), str(tmp_path / "a"), str(tmp_path / "b"),
                     "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "30 in-distribution rollouts (10 successes)" in text and "4 shifted" in text
    assert "all_in_distribution" in text and "warning:" in text    # 10 successes: too few, fallback said
    stored = Contract.load(out).metadata[METADATA_KEY]
    assert stored["calibrated_on"] == "all_in_distribution" and stored["n_episodes"] == 30
    assert stored["policy"] == "point-follower"
    guard = SafetyGuard(Contract.load(out), "monitor", executed_steps=K, backend="numpy")
    assert sum(_alarms(guard, _rollouts(6, 10, 0.9))) >= 9
    # refusals: another policy name, too few rollouts, no observations
    assert cli_main(["calibrate-policy", str(tmp_path / "c.json"), str(tmp_path / "a"), "--out", str(out),
                     "--policy", "other"]) == 2
    assert "0 in-distribution rollouts of 'other'" in capsys.readouterr().err


@pytest.fixture(scope="module")
def http(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    from safecontract.proxy.service.config import ProxyConfig
    from safecontract.proxy.service.server import ProxyServer

    tmp = tmp_path_factory.mktemp("policy-rest")
    cfg = ProxyConfig(upstream="ws://127.0.0.1:9", port=0, token="policy-token-0123456789",
                      db_path=tmp / "db.sqlite", log_level="warning")
    with ProxyServer(cfg) as server, httpx.Client(base_url=server.http_url, timeout=60) as client:
        yield client


def _records(episodes: list[tuple[list[ChunkView], list[np.ndarray]]], successes: list[bool]) -> list[dict]:
    return [{"success": ok, "chunks": [r.tolist() for r in raws], "executed": [K] * len(raws),
             "observations": [{k: v.observation[k].tolist() for k in KEYS} for v in views]}
            for (views, raws), ok in zip(episodes, successes, strict=True)]


def test_rest_calibrates_a_stored_contract_on_the_policys_rollouts(http: httpx.Client) -> None:
    auth = {"Authorization": "Bearer policy-token-0123456789"}
    assert http.put("/v1/contracts/arm", json=_contract().to_dict(), headers=auth).status_code == 200
    body = {"policy": "point-follower", "beta": 0.1, "episodes": _records(_rollouts(0, 30, 0.5), [True] * 30)}
    r = http.post("/v1/contracts/arm/calibrate-policy", json=body, headers=auth)
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["version"] == 2 and got["alarm"]["calibrated_on"] == "successes" and got["alarm"]["n_episodes"] == 30
    stored = http.get("/v1/contracts/arm").json()
    assert stored["source"] == "calibrate-policy" and stored["contract"]["metadata"][METADATA_KEY]["policy"] == \
        "point-follower"
    guard = SafetyGuard(Contract.from_dict(stored["contract"]), "monitor", executed_steps=K, backend="numpy")
    assert sum(_alarms(guard, _rollouts(7, 10, 0.9))) >= 9
    # what is wrong is said, nothing is stored
    for bad, status, fragment in (
            ({**body, "policy": None}, 422, "policy"),
            ({**body, "monitor": "nope"}, 422, "unknown monitor"),
            ({**body, "episodes": body["episodes"][:3]}, 422, "at least 5"),
            ({**body, "beta": 2}, 422, "beta"),
            ({**body, "extra": 1}, 422, "unknown keys"),
            ({**body, "episodes": [{**e, "observations": [{"observation.state": [1.0]}] * 3}
                                   for e in body["episodes"]]}, 422, "one entry per chunk")):
        r = http.post("/v1/contracts/arm/calibrate-policy", json=bad, headers=auth)
        assert r.status_code == status and fragment in r.text, (fragment, r.text[:300])
    assert http.post("/v1/contracts/nothing-here/calibrate-policy", json=body, headers=auth).status_code == 404
    assert http.post("/v1/contracts/arm/calibrate-policy", json=body).status_code == 401
    assert http.get("/v1/contracts/arm").json()["version"] == 2


def test_a_proxy_session_raises_the_policy_alarm_from_the_robots_observations(tmp_path: Path) -> None:
    # A real proxy and upstream on loopback: the robot's frames carry observation.state, which the guard's
    # fitted families read (and the contract's state_key); a robot that does not move as the policy asks is
    # a world that answers differently: the policy alarm fires, and the safety report says it is that alarm.
    import sys

    import websockets.sync.client

    sys.path.insert(0, str(Path(__file__).parent))
    from upstream_fixtures import UpstreamServer

    from safecontract.proxy.service.config import ProxyConfig
    from safecontract.proxy.service.server import ProxyServer
    from safecontract.wire import msgpack_numpy as wire

    contract, _ = _calibrated()
    path = tmp_path / "policy.json"
    contract.to_json(path)
    with UpstreamServer(horizon=K, dim=2) as up:
        cfg = ProxyConfig(upstream=up.url, port=0, contract=str(path), db_path=tmp_path / "p.db", mode="monitor",
                          log_level="warning", upstream_timeout=5.0, first_upstream_timeout=5.0)
        with ProxyServer(cfg) as srv:
            with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
                sid = wire.unpackb(ws.recv(timeout=10))["safety"]["session_id"]
                reports = []
                for _ in range(10):
                    ws.send(wire.packb({"observation.state": np.array([250.0, 250.0])}))
                    reports.append(wire.unpackb(ws.recv(timeout=10))["safety"])
            session = srv.service.registry.get(sid)
            assert session.last_report["detector"]["kind"] == KIND
            assert session.last_report["monitors"]["dynamics_residual"] > contract.metadata[METADATA_KEY]["threshold"]
            assert any(r["alarm"] for r in reports)       # reached the robot (one chunk after it fired)
            assert up.requests[-1]["observation.state"].tolist() == [250.0, 250.0]


def test_the_proxy_calibrates_the_policy_alarm_on_the_sessions_it_recorded(tmp_path: Path) -> None:
    # A real proxy (--record-rollouts) and upstream on loopback; one robot connection runs several episodes
    # (in-band resets) and posts an outcome for all but the last. Calibrating on the stored sessions must give
    # exactly what the same rollouts, as the robot saw them, give in a calibrate-policy body.
    import sys

    import websockets.sync.client

    sys.path.insert(0, str(Path(__file__).parent))
    from upstream_fixtures import UpstreamServer

    from safecontract.proxy.service.config import ProxyConfig
    from safecontract.proxy.service.server import ProxyServer
    from safecontract.wire import msgpack_numpy as wire

    token = "rollout-token-0123456789"
    auth = {"Authorization": f"Bearer {token}"}
    rng = np.random.default_rng(3)
    keys = ["observation.environment_state", "observation.state"]
    with UpstreamServer(horizon=K, dim=2) as up:
        cfg = ProxyConfig(upstream=up.url, port=0, contract="arm", db_path=tmp_path / "p.db", mode="monitor",
                          token=token, log_level="warning", upstream_timeout=5.0, first_upstream_timeout=5.0,
                          record_rollouts=True, rollout_keys=("observation.environment_state",))
        with ProxyServer(cfg) as srv, httpx.Client(base_url=srv.http_url, timeout=60) as http:
            assert http.put("/v1/contracts/arm", json=_contract().to_dict(), headers=auth).status_code == 200
            seen: list[dict] = []  # what the robot saw: the body calibrate-policy would get
            with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
                sid = wire.unpackb(ws.recv(timeout=10))["safety"]["session_id"]
                for episode in range(8):
                    chunks, observations = [], []
                    for step in range(6):
                        obs = {"observation.state": rng.uniform(0, 500, 2),
                               "observation.environment_state": rng.uniform(0, 500, 16),
                               "observation.image": np.zeros((48, 48, 3), dtype=np.uint8)}  # never recorded
                        ws.send(wire.packb({**obs, "reset": episode > 0 and step == 0}))
                        chunks.append(np.asarray(wire.unpackb(ws.recv(timeout=10))["safety"]["raw_actions"]).tolist())
                        observations.append({k: obs[k].tolist() for k in keys})
                    if episode < 7:  # the last episode gets no outcome: it is left out
                        ok = episode % 2 == 0
                        r = http.post(f"/v1/sessions/{sid}/outcome", json={"success": ok, "steps": 6 * K},
                                      headers=auth)
                        assert r.status_code == 200, r.text
                        seen.append({"success": ok, "chunks": chunks, "executed": [K] * 6,
                                     "observations": observations})
            body = {"policy": "fixture", "beta": 0.3, "observation_keys": keys}
            stored = http.post("/v1/contracts/arm/calibrate-policy/sessions", json=body, headers=auth)
            assert stored.status_code == 200, stored.text
            got = stored.json()
            assert got["version"] == 2 and got["sessions"] == {"episodes": 7, "successes": 4, "sessions": 1,
                                                               "left_out": {"no_outcome": 1, "held": 0}}
            direct = http.post("/v1/contracts/arm/calibrate-policy", json={**body, "episodes": seen}, headers=auth)
            assert direct.status_code == 200, direct.text
            assert got["alarm"]["n_episodes"] == direct.json()["alarm"]["n_episodes"] == 7
            assert got["alarm"]["thresholds"] == pytest.approx(direct.json()["alarm"]["thresholds"])
            assert got["alarm"]["observation_keys"] == keys
            assert 0 < got["alarm"]["thresholds"]["dynamics_residual"] < float("inf")
            versions = http.get("/v1/contracts/arm/versions", headers=auth).json()["versions"]
            assert [v["source"] for v in versions][-2:] == ["calibrate-policy-sessions", "calibrate-policy"]
            # refusals: a policy with no recorded episode, a bad body, no token
            r = http.post("/v1/contracts/arm/calibrate-policy/sessions", json={"policy": "other"}, headers=auth)
            assert r.status_code == 422 and "no recorded episode of policy 'other'" in r.text
            for bad in ({"policy": "fixture", "episodes": []}, {"policy": "fixture", "limit": 0}, {}):
                assert http.post("/v1/contracts/arm/calibrate-policy/sessions", json=bad,
                                 headers=auth).status_code == 422
            assert http.post("/v1/contracts/arm/calibrate-policy/sessions", json=body).status_code == 401
        # the CLI reads the same store offline and calibrates the same alarm
        from safecontract.cli import main as cli_main

        _contract().to_json(tmp_path / "c.json")
        assert cli_main(["calibrate-policy", str(tmp_path / "c.json"), "--store", str(tmp_path / "p.db"),
                         "--policy", "fixture", "--beta", "0.3", "--out", str(tmp_path / "cli.json")]) == 0
        cli = json.loads((tmp_path / "cli.json").read_text())["metadata"][METADATA_KEY]
        assert cli["thresholds"] == pytest.approx(got["alarm"]["thresholds"])
        assert cli_main(["calibrate-policy", str(tmp_path / "c.json"), "--store", str(tmp_path / "p.db"),
                         "--out", str(tmp_path / "x.json")]) == 2  # --store needs --policy
        # retention applies to the recorded rollouts too
        from safecontract.proxy.service.store import Store

        store = Store(tmp_path / "p.db")
        assert len(store.stored_rollouts("fixture")[0]) == 7
        store.prune_audit(max_rows=1)
        assert store.stored_rollouts("fixture")[0] == []
        store.close()


def test_a_proxy_that_does_not_record_rollouts_says_how_to(http: httpx.Client) -> None:
    auth = {"Authorization": "Bearer policy-token-0123456789"}
    assert http.put("/v1/contracts/arm2", json=_contract().to_dict(), headers=auth).status_code == 200
    r = http.post("/v1/contracts/arm2/calibrate-policy/sessions", json={"policy": "fixture"}, headers=auth)
    assert r.status_code == 422 and "--record-rollouts" in r.text
    assert http.post("/v1/contracts/nothing/calibrate-policy/sessions", json={"policy": "fixture"},
                     headers=auth).status_code == 404
