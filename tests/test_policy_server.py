"""Policy server against the real openpi client (WebsocketClientPolicy, ActionChunkBroker), loopback only."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import websockets.sync.client as ws_client
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus

from safecontract.cli import build_parser
from safecontract.sim_server.policies import make_policy
from safecontract.sim_server.policies.base import PolicyInputError, SinePolicy, make_metadata
from safecontract.sim_server.policy_server import PolicyServerThread
from safecontract.wire.msgpack_numpy import WireLimits, packb, unpackb

H, D = 10, 3
REPO = Path(__file__).resolve().parents[1]

# openpi-client 0.1.2 calls websockets' connect() without a context manager (protocols.md §1.1).
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


class Recorder:
    """Scripted ChunkPolicy that records resets and observations (and can fail on demand)."""

    def __init__(self, fail: BaseException | None = None, shape: tuple[int, int] = (H, D)) -> None:
        self.metadata = make_metadata("recorder", D, H, ["observation.state"], action_low=[0.0] * D,
                                      action_high=[1.0] * D)
        self.fail = fail
        self.shape = shape
        self.resets: list[int | None] = []
        self.seen: list[dict] = []
        self.calls = 0

    def reset(self, seed: int | None = None) -> None:
        self.resets.append(seed)
        self.calls = 0

    def infer(self, obs: dict) -> np.ndarray:
        self.seen.append(dict(obs))
        if self.fail is not None:
            raise self.fail
        self.calls += 1
        return np.full(self.shape, float(self.calls), dtype=np.float32)


@pytest.fixture
def sine_server():
    with PolicyServerThread(SinePolicy(action_dim=D, horizon=H)) as srv:
        yield srv


def _client(srv: PolicyServerThread, **kw) -> WebsocketClientPolicy:
    return WebsocketClientPolicy("127.0.0.1", srv.port, **kw)


def test_healthz_and_plain_http(sine_server: PolicyServerThread) -> None:
    with urllib.request.urlopen(f"http://127.0.0.1:{sine_server.port}/healthz", timeout=5) as resp:
        assert resp.status == 200 and resp.read() == b"OK\n"
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(f"http://127.0.0.1:{sine_server.port}/other", timeout=5)
    assert info.value.code == 426
    info.value.close()


def test_metadata_first_and_response_shape(sine_server: PolicyServerThread) -> None:
    client = _client(sine_server)
    meta = client.get_server_metadata()
    assert meta["policy"] == "sine" and meta["action_dim"] == D and meta["action_horizon"] == H
    assert meta["obs_keys"] == [] and len(meta["action_low"]) == D
    first = client.infer({"observation.state": np.zeros(2)})
    assert first["actions"].shape == (H, D) and first["actions"].dtype == np.float64
    assert set(first) == {"actions", "server_timing", "policy_timing"}
    assert set(first["server_timing"]) == {"infer_ms"}  # prev_total_ms only from the 2nd request
    second = client.infer({})
    assert set(second["server_timing"]) == {"infer_ms", "prev_total_ms"}
    assert second["server_timing"]["prev_total_ms"] > 0
    assert second["policy_timing"]["infer_ms"] <= second["server_timing"]["infer_ms"]
    assert not np.array_equal(first["actions"], second["actions"])  # the sine moved on
    client._ws.close()


def test_any_path_is_accepted(sine_server: PolicyServerThread) -> None:
    client = WebsocketClientPolicy(f"ws://127.0.0.1:{sine_server.port}/some/deep/path")
    assert client.get_server_metadata()["policy"] == "sine"
    assert client.infer({})["actions"].shape == (H, D)


def test_action_chunk_broker_steps_through_chunks() -> None:
    reference = SinePolicy(action_dim=D, horizon=H)
    reference.reset(5)
    chunks = [reference.infer({}) for _ in range(3)]
    with PolicyServerThread(SinePolicy(action_dim=D, horizon=H)) as srv:
        broker = ActionChunkBroker(_client(srv), action_horizon=4)  # execute K=4 of each H=10 chunk
        steps = [broker.infer({"reset": True, "seed": 5} if i == 0 else {}) for i in range(12)]
    got = np.stack([s["actions"] for s in steps])
    assert got.shape == (12, D)
    want = np.concatenate([c[:4] for c in chunks])
    assert np.allclose(got, want)
    assert isinstance(steps[0]["server_timing"]["infer_ms"], float)  # non-array leaves pass through


def test_reset_and_seed_reach_the_policy_and_are_stripped() -> None:
    policy = Recorder()
    with PolicyServerThread(policy) as srv:
        client = _client(srv)
        client.infer({"reset": True, "seed": np.int64(42), "observation.state": np.ones(2)})
        client.infer({"observation.state": np.ones(2)})
        client.infer({"reset": np.bool_(True)})
        client.infer({"reset": False, "seed": 3})
    assert policy.resets == [42, None]
    assert all("reset" not in obs and "seed" not in obs for obs in policy.seen)
    assert np.array_equal(policy.seen[0]["observation.state"], np.ones(2))


def test_seeded_episodes_are_deterministic() -> None:
    spec = "sine+noise+spike:p=0.1"
    with PolicyServerThread(make_policy(spec, horizon=H, action_dim=D)) as srv:
        runs = []
        for _ in range(2):
            client = _client(srv)  # one connection per episode, like the sim robots
            runs.append(np.stack([client.infer({"reset": True, "seed": 11} if i == 0 else {})["actions"]
                                  for i in range(5)]))
            client._ws.close()
        other = _client(srv).infer({"reset": True, "seed": 12})["actions"]
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0][0], other)


def _expect_error_then_1011(client: WebsocketClientPolicy, obs: dict) -> str:
    with pytest.raises(RuntimeError) as info:
        client.infer(obs)
    text = str(info.value)
    assert "Traceback" not in text and len(text) < 200
    with pytest.raises(ConnectionClosed) as closed:
        client.infer({})
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1011
    return text


def test_policy_exception_is_a_short_text_frame_then_1011(caplog: pytest.LogCaptureFixture) -> None:
    policy = Recorder(fail=RuntimeError("secret internal detail /home/x"))
    with PolicyServerThread(policy) as srv:
        text = _expect_error_then_1011(_client(srv), {})
        assert "internal policy error" in text and "secret" not in text
        policy.fail = None
        assert _client(srv).infer({})["actions"].shape == (H, D)  # the server keeps serving
    assert any("policy inference failed" in r.getMessage() for r in caplog.records)
    assert any(r.exc_info for r in caplog.records)  # traceback goes to the log, not the wire


def test_policy_input_error_message_is_forwarded() -> None:
    with PolicyServerThread(Recorder(fail=PolicyInputError("observation lacks 'observation.state'"))) as srv:
        text = _expect_error_then_1011(_client(srv), {})
    assert "bad observation: observation lacks 'observation.state'" in text


def test_wrong_output_shape_is_an_error() -> None:
    with PolicyServerThread(Recorder(shape=(H + 1, D))) as srv:
        assert "internal policy error" in _expect_error_then_1011(_client(srv), {})


@contextlib.contextmanager
def _raw(srv: PolicyServerThread, **kw):
    """A plain websockets client (not openpi's), for frames openpi's client cannot send."""
    with ws_client.connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None, **kw) as conn:
        unpackb(conn.recv(timeout=5))  # metadata
        yield conn


@pytest.mark.parametrize("frame,reason", [
    (msgpack.packb({"x": {b"__ndarray__": True, b"data": b"A" * 8, b"dtype": "|O", b"shape": [1]}}),
     "unsupported dtype"),
    (msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\x00" * 9, b"dtype": "<f4", b"shape": [2]}}), "length"),
    (b"\xc1", "malformed msgpack"),
    (packb([1, 2]), "expected a map"),
    ("a text frame", "expected a binary"),
    (packb({"seed": -1}), "seed"),
])
def test_bad_observations_are_rejected(frame: bytes | str, reason: str) -> None:
    policy = Recorder()
    with PolicyServerThread(policy) as srv:
        with _raw(srv) as conn:
            conn.send(frame)
            reply = conn.recv(timeout=5)
            assert isinstance(reply, str) and reason in reply and reply.startswith("bad observation")
            with pytest.raises(ConnectionClosed) as closed:
                conn.recv(timeout=5)
            assert closed.value.rcvd.code == 1011
    assert policy.seen == []  # the policy never saw it


def test_frames_over_the_limit_are_refused() -> None:
    with PolicyServerThread(Recorder(), limits=WireLimits(max_frame_bytes=1024)) as srv:
        with _raw(srv) as conn:
            conn.send(packb({"img": np.zeros(4096, np.uint8)}))
            with pytest.raises(ConnectionClosed) as closed:
                conn.recv(timeout=5)
            assert closed.value.rcvd.code == 1009  # message too big


@pytest.mark.parametrize("mode", ["close", "abort"])
def test_drop_fault_disconnects_after_n_chunks(mode: str) -> None:
    with PolicyServerThread(make_policy(f"sine+drop:after=3,mode={mode}", horizon=H, action_dim=D)) as srv:
        client = _client(srv)
        for _ in range(3):
            assert client.infer({})["actions"].shape == (H, D)
        with pytest.raises(ConnectionClosed) as closed:
            client.infer({})
        if mode == "close":
            assert closed.value.rcvd.code == 1011
        else:
            assert closed.value.rcvd is None  # no close frame: an abrupt disconnect
        assert _client(srv).infer({})["actions"].shape == (H, D)  # other connections unaffected


def test_pings_are_answered_during_slow_inference() -> None:
    with PolicyServerThread(make_policy("sine+slow:ms=700", horizon=H, action_dim=D)) as srv:
        # Keepalive far shorter than the inference: openpi's in-loop inference would miss pongs.
        with _raw(srv, ping_interval=0.05, ping_timeout=0.2) as conn:
            t0 = time.perf_counter()
            conn.send(packb({}))
            reply = unpackb(conn.recv(timeout=10))
            assert time.perf_counter() - t0 >= 0.7
            assert reply["actions"].shape == (H, D)
            assert reply["policy_timing"]["infer_ms"] >= 700


def test_api_key() -> None:
    with PolicyServerThread(SinePolicy(action_dim=D, horizon=H), api_key="s3cret") as srv:
        with pytest.raises(InvalidStatus) as info:
            _client(srv)
        assert info.value.response.status_code == 401
        with pytest.raises(InvalidStatus):
            _client(srv, api_key="wrong")
        assert _client(srv, api_key="s3cret").infer({})["actions"].shape == (H, D)
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=5) as resp:
            assert resp.status == 200  # health stays open


def test_metadata_must_be_msgpack_safe() -> None:
    policy = SinePolicy(action_dim=D, horizon=H)
    policy.metadata = {**policy.metadata, "bad": object()}
    with pytest.raises(TypeError):
        PolicyServerThread(policy)


def test_cli_help_and_bad_policy(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["policy-server", "--help"])
    out = capsys.readouterr().out
    for word in ("--policy", "--fault", "--seed", "--horizon", "quantize", "stall", "drop", "synthetic"):
        assert word in out
    args = parser.parse_args(["policy-server", "--policy", "no-such-policy"])
    assert args.func(args) == 2
    assert "unknown policy" in capsys.readouterr().err


def test_cli_serves_until_sigterm() -> None:
    env = dict(os.environ, HF_HUB_OFFLINE="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "safecontract", "policy-server", "--policy", "sine+noise:sigma=5",
         "--port", "0", "--seed", "1", "--horizon", "7", "--log-level", "WARNING"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
    )
    try:
        line = proc.stdout.readline()  # "serving 'sine+noise:sigma=5' on ws://127.0.0.1:PORT ..."
        assert "serving" in line, proc.stderr.read() if proc.poll() is not None else line
        url = line.split(" on ")[1].split()[0]
        client = WebsocketClientPolicy(url)
        assert client.get_server_metadata()["policy"] == "sine+noise:sigma=5"
        assert client.infer({"reset": True, "seed": 1})["actions"].shape == (7, 2)
        client._ws.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
    assert rc == 0


# ------------------------------------------------------------------ per-connection policies, routes
def test_a_factory_gives_every_connection_its_own_policy_and_routes_select_by_path():
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from safecontract.sim_server.policies import make_policy
    from safecontract.sim_server.policy_server import PolicyServerThread

    made: list[object] = []

    def sine_factory():
        p = make_policy("sine", horizon=5, action_dim=2)
        made.append(p)
        return p

    def hold_factory():
        return make_policy("hold", horizon=5, action_dim=2)

    with PolicyServerThread(sine_factory, routes={"/held": hold_factory}) as srv:
        a = WebsocketClientPolicy(f"{srv.url}/")
        b = WebsocketClientPolicy(f"{srv.url}/")
        a.infer({"x": np.zeros(1)})
        b.infer({"x": np.zeros(1)})
        # one probe instance at start-up is handed to the first connection; the second gets a new one
        assert len(made) == 2 and made[0] is not made[1]
        h = WebsocketClientPolicy(f"{srv.url}/held")
        assert h.get_server_metadata()["policy"] == "hold"
        assert a.get_server_metadata()["policy"] == "sine"
        from websockets.exceptions import ConnectionClosedError
        from websockets.sync.client import connect

        with connect(f"{srv.url}/nope") as ws:  # an unknown path: error text frame, then close 1011
            assert "no policy at path '/nope'" in ws.recv(timeout=5)
            with pytest.raises(ConnectionClosedError) as closed:
                ws.recv(timeout=5)
            assert closed.value.rcvd.code == 1011


# ------------------------------------------------------------------ policies in worker processes
@pytest.fixture(scope="module")
def pool():
    from safecontract.sim_server.process_pool import ProcessPolicyPool

    with ProcessPolicyPool(2) as p:
        yield p


def test_worker_policies_serve_the_same_chunks_and_spread_over_processes(pool) -> None:
    import functools

    build = functools.partial(make_policy, "sine+noise:sigma=0.1", horizon=H, action_dim=D)
    local = build()
    local.reset(7)
    want = [local.infer({}) for _ in range(3)]
    with PolicyServerThread(pool.factory(build)) as srv:
        # The route's start-up instance (its metadata) pins no worker until a connection uses it.
        assert [w.open for w in pool._workers] == [0, 0]
        a, b = _client(srv), _client(srv)
        got = [a.infer({"reset": True, "seed": 7} if i == 0 else {})["actions"] for i in range(3)]
        b.infer({"reset": True, "seed": 7})
        # Each policy is placed at its first call, in the worker with the fewest policies in use.
        assert sorted(w.open for w in pool._workers) == [1, 1]
        a._ws.close()
        b._ws.close()
        deadline = time.monotonic() + 5
        while sum(w.open for w in pool._workers) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [w.open for w in pool._workers] == [0, 0]  # closed connections free their policies
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert len({w.process.pid for w in pool._workers} | {os.getpid()}) == 3


def test_worker_errors_keep_their_meaning_over_the_pipe(pool) -> None:
    import functools

    from safecontract.sim_server.policies.base import PolicyDisconnect

    remote = pool.new_policy(functools.partial(make_policy, "sine+drop:after=1,mode=abort", horizon=H, action_dim=D))
    assert remote.metadata["policy"] == "sine+drop:after=1:mode=abort"
    assert remote.infer({}).shape == (H, D)
    with pytest.raises(PolicyDisconnect) as info:
        remote.infer({})
    assert info.value.abort is True
    remote.close()
    with pytest.raises(ValueError, match="unknown policy"):
        pool.new_policy(functools.partial(make_policy, "no-such-policy"))
    assert sum(w.open for w in pool._workers) == 0
    # An exception of any other type reaches the server as a RuntimeError naming it, never silently.
    with pytest.raises(RuntimeError, match="RuntimeError: unknown worker operation"):
        pool._workers[0].call("bogus", 0)
    drop = pool.factory(functools.partial(make_policy, "sine+drop:after=2,mode=close", horizon=H, action_dim=D))
    with PolicyServerThread(drop) as srv:
        client = _client(srv)
        for _ in range(2):
            client.infer({})
        with pytest.raises(ConnectionClosed) as closed:
            client.infer({})
        assert closed.value.rcvd.code == 1011


def test_cli_processes_option(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    args = parser.parse_args(["policy-server", "--policy", "sine", "--processes", "2", "--shared-instance"])
    assert args.func(args) == 2
    assert "--processes" in capsys.readouterr().err
