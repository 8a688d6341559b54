"""The episode runner end to end: real openpi-client against a minimal openpi-protocol server.

The server here is a few lines of websockets + openpi_client.msgpack_numpy (the openpi server's
behaviour: metadata frame on connect, lock-step request/response, traceback text frame + close 1011
on error). Its ``fake_proxy`` option adds a proxy-like ``"safety"`` entry and a session id so the
runner's raw-vs-executed recording, safety tallies and outcome POSTs are exercised.
"""

from __future__ import annotations

import http.server
import json
import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import pytest
from openpi_client import msgpack_numpy
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from safecontract.cli import main as cli_main
from safecontract.clients.episode import post_outcome
from safecontract.clients.runfolder import load_episode, read_index, summarize
from safecontract.clients.runner import RunConfig, run
from safecontract.formats import load_episodes
from safecontract.sim_server.policies.pusht_expert import PushTExpert


class HoldPolicy:
    """Stays where the agent is: fast 300-step episodes that never succeed."""

    metadata: ClassVar[dict[str, Any]] = {"policy": "hold", "action_dim": 2, "action_horizon": 10,
                                          "obs_keys": ["observation.state", "observation.environment_state"]}

    def reset(self, seed: int | None = None) -> None:
        pass

    def infer(self, obs: dict) -> np.ndarray:
        return np.repeat(np.asarray(obs["observation.state"], dtype=np.float64)[None], 10, axis=0)


@dataclass
class Server:
    url: str
    connections: int = 0
    seeds: list[int] = field(default_factory=list)  # "seed" of every reset observation
    resets_per_connection: list[int] = field(default_factory=list)


@pytest.fixture
def policy_server() -> Iterator[Callable[..., Server]]:
    servers = []

    def start(make_policy: Callable[[], Any], *, fake_proxy: bool = False,
              fail_after: int | None = None, fail_mode: str = "drop") -> Server:
        state = Server(url="")

        def handler(ws) -> None:
            conn = state.connections
            state.connections += 1
            state.resets_per_connection.append(0)
            policy = make_policy()
            meta = dict(policy.metadata)
            if fake_proxy:
                meta["safety"] = {"session_id": f"s{conn}", "mode": "clip", "contract": "test"}
            ws.send(msgpack_numpy.packb(meta))
            n = 0
            while True:
                try:
                    msg = ws.recv()
                except ConnectionClosed:
                    return
                obs = msgpack_numpy.unpackb(msg)
                n += 1
                if fail_after is not None and n > fail_after:
                    if fail_mode == "error":  # openpi's way: traceback text frame, then 1011
                        ws.send("Traceback (most recent call last):\nRuntimeError: boom")
                        ws.close(1011, "Internal server error. Traceback included in previous frame.")
                    else:
                        ws.close()
                    return
                if obs.get("reset"):
                    state.resets_per_connection[-1] += 1
                    state.seeds.append(int(obs["seed"]))
                    policy.reset(obs.get("seed"))
                actions = np.asarray(policy.infer(obs), dtype=np.float64)
                resp: dict[str, Any] = {"actions": actions}
                if fake_proxy:
                    h = len(actions)
                    # raw = what the "policy" sent; actions = what the "proxy" passed on.
                    resp["safety"] = {"raw_actions": actions + 1.0, "modified": np.ones(h, dtype=bool),
                                      "chunk": n - 1, "held": n == 1, "hold_reason": "test" if n == 1 else None,
                                      "alarm": n == 2, "modified_steps": h,
                                      "violation_counts": {"velocity": 2, "bounds": 0},
                                      "detector": {"statistic": 0.5, "threshold": 4.0}}
                ws.send(msgpack_numpy.packb(resp))

        srv = serve(handler, "127.0.0.1", 0, compression=None, max_size=None)
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        servers.append(srv)
        state.url = f"ws://127.0.0.1:{srv.socket.getsockname()[1]}"
        return state

    yield start
    for srv in servers:
        srv.shutdown()


@pytest.fixture
def outcome_api() -> Iterator[tuple[str, list[tuple[str, dict]]]]:
    posts: list[tuple[str, dict]] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_POST(self) -> None:
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            posts.append((self.path, body))
            known = self.path.startswith("/v1/sessions/s") and self.path.endswith("/outcome")
            self.send_response(200 if known else 404)
            self.end_headers()
            self.wfile.write(b"{}")

        def log_message(self, *args: Any) -> None:
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}", posts
    httpd.shutdown()
    httpd.server_close()


def test_end_to_end_run_folder_safety_outcomes_and_resume(tmp_path, policy_server, outcome_api) -> None:
    api, posts = outcome_api
    srv = policy_server(lambda: PushTExpert(8), fake_proxy=True)
    out = tmp_path / "run"
    cfg = RunConfig(task="pusht", server=srv.url, episodes=2, seed=5, out=str(out), proxy_api=api)
    recs = run(cfg, progress=False)
    assert [r["index"] for r in recs] == [0, 1] and [r["seed"] for r in recs] == [5, 6]
    assert srv.connections == 2 and srv.resets_per_connection == [1, 1] and srv.seeds == [5, 6]
    assert (out / "run.json").exists()
    run_json = json.loads((out / "run.json").read_text())
    assert run_json["config"]["task"] == "pusht" and run_json["robot_profile"]["name"] == "pusht"
    assert run_json["summary"]["episodes"] == 2
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2
    for rec in map(json.loads, lines):
        assert rec["success"] is True and "error" not in rec
        assert rec["exec_steps"] == 8 and rec["session_id"] == f"s{rec['index']}"
        arrays = load_episode(out, rec["index"])
        t = rec["steps"]
        assert arrays["executed_actions"].shape == (t, 2) and arrays["raw_actions"].shape == (t, 2)
        np.testing.assert_allclose(arrays["raw_actions"], arrays["executed_actions"] + 1.0)
        assert arrays["safety_modified"].shape == (t,) and arrays["safety_modified"].all()
        assert arrays["coverage"].shape == (t,)
        assert math.isclose(rec["coverage"], arrays["coverage"][-1]) and rec["coverage"] > 0.95
        assert math.isclose(rec["max_coverage"], arrays["coverage"].max())
        chunks = math.ceil(t / 8)
        assert int(arrays["chunk_start"].sum()) == chunks
        s = rec["safety"]
        assert s["chunks"] == chunks and s["violations"]["velocity"] == 2 * chunks
        assert s["holds"] == 1 and s["alarms"] == 1 and s["hold_reasons"] == {"test": 1}
        assert rec["outcome_posted"] is True
    assert sorted(p for p, _ in posts) == ["/v1/sessions/s0/outcome", "/v1/sessions/s1/outcome"]
    assert all(set(b) == {"success", "steps", "coverage"} and b["success"] is True for _, b in posts)

    # Resume: a third episode is added; the two recorded ones are not run again.
    recs = run(RunConfig(task="pusht", server=srv.url, episodes=3, seed=5, out=str(out), proxy_api=api),
               progress=False)
    assert srv.connections == 3 and srv.seeds == [5, 6, 7]
    assert [r["index"] for r in recs] == [0, 1, 2]
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3
    assert summarize(recs)["successes"] == 3
    with pytest.raises(ValueError, match="seed"):
        run(RunConfig(task="pusht", server=srv.url, episodes=3, seed=99, out=str(out)), progress=False)


@pytest.mark.parametrize("fail_mode", ["drop", "error"])
def test_server_failure_mid_episode_is_recorded_and_run_continues(tmp_path, policy_server, fail_mode) -> None:
    srv = policy_server(HoldPolicy, fail_after=2, fail_mode=fail_mode)
    out = tmp_path / "run"
    recs = run(RunConfig(task="pusht", server=srv.url, episodes=2, out=str(out)), progress=False)
    assert len(recs) == 2 and srv.connections == 2
    for rec in recs:
        assert rec["success"] is False and rec["error"]
        assert rec["steps"] == 20  # 2 chunks of K = 10 executed before the failure
        assert load_episode(out, rec["index"])["executed_actions"].shape == (20, 2)
    if fail_mode == "error":
        assert "RuntimeError" in recs[0]["error"] and "boom" in recs[0]["error"]
    # Errored episodes are re-run on resume.
    ok = policy_server(HoldPolicy)
    recs = run(RunConfig(task="pusht", server=ok.url, episodes=2, out=str(out)), progress=False)
    assert ok.connections == 2 and all("error" not in r and r["steps"] == 300 for r in recs)
    assert sorted(read_index(out)) == [0, 1]


def test_unreachable_server_and_404_outcome(tmp_path, outcome_api) -> None:
    import socket

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    recs = run(RunConfig(task="pusht", server=f"127.0.0.1:{port}", episodes=1, out=str(tmp_path / "r")),
               progress=False)
    assert recs[0]["success"] is False and "Connection" in recs[0]["error"] and recs[0]["steps"] == 0
    api, posts = outcome_api
    assert post_outcome(api, "unknown-session", {"success": True, "steps": 3, "coverage": None}) is None
    assert posts[-1][0] == "/v1/sessions/unknown-session/outcome"
    with pytest.raises(ValueError):
        RunConfig(task="pusht", server="http://x:1", episodes=1).validate()


def test_parallel_workers_and_exec_steps(tmp_path, policy_server) -> None:
    srv = policy_server(HoldPolicy)
    out = tmp_path / "par"
    recs = run(RunConfig(task="pusht", server=srv.url, episodes=2, out=str(out), workers=2, exec_steps=4),
               progress=False)
    assert [r["index"] for r in recs] == [0, 1] and srv.connections == 2
    assert all(r["exec_steps"] == 4 and r["steps"] == 300 and not r.get("error") for r in recs)
    assert sorted(srv.seeds) == [0, 1]
    assert int(load_episode(out, 0)["chunk_start"].sum()) == 75  # 300 steps / K = 4


def test_sim_cli_with_save_demos(tmp_path, policy_server, capsys) -> None:
    srv = policy_server(lambda: PushTExpert(8))
    out, demos = tmp_path / "cli", tmp_path / "demos"
    rc = cli_main(["sim", "pusht", "--server", srv.url, "--episodes", "1", "--seed", "3", "--out", str(out),
                   "--save-demos", str(demos), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "success 1/1" in text and "mean" in text
    eps = load_episodes(demos / "demos.npz")  # calibration's reader
    rec = json.loads((out / "episodes.jsonl").read_text())
    assert len(eps) == 1 and eps[0].shape == (rec["steps"], 2)
    np.testing.assert_array_equal(eps[0], load_episode(out, 0)["executed_actions"])


def test_against_the_project_policy_server(tmp_path) -> None:
    """The runner + the real openpi-client against safecontract's own policy server."""
    from safecontract.sim_server.policy_server import PolicyServerThread

    with PolicyServerThread(PushTExpert(8)) as srv:
        recs = run(RunConfig(task="pusht", server=f"127.0.0.1:{srv.port}", episodes=1, seed=0,
                             out=str(tmp_path / "ps")), progress=False)
    assert recs[0]["success"] is True and "error" not in recs[0] and recs[0]["safety"] is None
    arrays = load_episode(tmp_path / "ps", 0)
    np.testing.assert_array_equal(arrays["raw_actions"], arrays["executed_actions"])


def test_camera_frames_ride_only_on_the_observations_that_start_a_chunk(tmp_path, policy_server) -> None:
    """camera=True: every request (a chunk start) carries the robot's rendered frame; no other step renders."""
    seen: list[dict[str, Any]] = []

    class Recorder(HoldPolicy):
        def infer(self, obs: dict) -> np.ndarray:
            seen.append({k: (v.shape, v.dtype) for k, v in obs.items() if isinstance(v, np.ndarray)})
            return super().infer(obs)

    srv = policy_server(Recorder)
    records = run(RunConfig(task="pusht", server=srv.url, episodes=1, out=str(tmp_path / "cam"), camera=True,
                            task_kwargs={"max_steps": 30}), progress=False)
    assert records[0]["steps"] == 30 and not records[0].get("error")
    assert len(seen) == 3  # 30 steps, chunks of 10: three requests
    assert all(s["observation.image"] == ((160, 160, 3), np.dtype(np.uint8)) for s in seen)
    plain: list[dict[str, Any]] = []
    seen_before = len(seen)
    run(RunConfig(task="pusht", server=srv.url, episodes=1, out=str(tmp_path / "plain"),
                  task_kwargs={"max_steps": 20}), progress=False)
    plain = seen[seen_before:]
    assert len(plain) == 2 and all("observation.image" not in s for s in plain)  # off by default
