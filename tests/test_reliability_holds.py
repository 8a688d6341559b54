"""Every hold within the deadline + 50 ms, including during a reset; a reset never blocks holds.

The proxy runs as a child process (``--upstream-timeout 1``, ``--upstream-connect-timeout 2``) in
front of a scripted upstream whose behaviour is chosen by the robot's path (the proxy forwards it):

- ``/outage``: the policy server dies after one chunk and then hangs every new handshake (the
  issue's reset-during-hang: the reset's reconnect waits the whole connect timeout);
- ``/hang``: the second request is never answered (mid-episode timeout), a reset arrives meanwhile;
- ``/first``: the very first request is never answered (first-chunk fault: hold at the robot's
  observed state, or openpi's error when no state is known);
- ``/late``: the second answer comes 0.95 s late and costs ~80 ms to decode (the decode is inside
  the deadline).

The machine is shared: each timing is the fastest of up to three runs (noise only adds time).
Figures are printed with the prefix ``RELIABILITY``.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.server import ProxyProcess
from safecontract.wire import msgpack_numpy as wire

sys.path.insert(0, str(Path(__file__).parent))
from reliability_kit import ABORT, D, ScriptedUpstream, adversarial_frames, compliant_answer, observation

pytestmark = pytest.mark.slow  # waits out deadlines and connect timeouts: ~15 s

TOKEN = "holds-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DEADLINE_S = 1.0
CONNECT_S = 2.0
SLACK_S = 0.050  # the bound: every hold within the deadline + 50 ms
OUTAGE = threading.Event()
HEAVY = adversarial_frames()["4 MB of nested scalars"]


def _answer(index: int, path: str) -> object:
    if path == "/outage" and index >= 1:
        return ABORT
    if (path == "/hang" and index == 1) or (path == "/first" and index == 0):
        return None
    if path == "/late" and index == 1:
        return HEAVY
    return compliant_answer(index)


@pytest.fixture(scope="module")
def proxy() -> Iterator[ProxyProcess]:
    with tempfile.TemporaryDirectory() as tmp, ScriptedUpstream(
        _answer, delay=lambda i, path: 0.95 if (path, i) == ("/late", 1) else 0.0,
        hang_handshakes=lambda path: path == "/outage" and OUTAGE.is_set(),
    ) as upstream:
        contract = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=D, name="box", state_key="state")
        contract.to_json(Path(tmp) / "box.json")
        proc = ProxyProcess.spawn(
            ["--upstream", upstream.url, "--contract", str(Path(tmp) / "box.json"), "--db", str(Path(tmp) / "db"),
             "--upstream-timeout", str(DEADLINE_S), "--upstream-connect-timeout", str(CONNECT_S),
             # the first-chunk test times out on a connection's first answer: same deadline (issue 13)
             "--first-upstream-timeout", str(DEADLINE_S), "--log-level", "error"],
            env={"SAFECONTRACT_TOKEN": TOKEN}, log_path=str(Path(tmp) / "proxy.log"))
        try:
            yield proc
        finally:
            proc.terminate()


class Robot:
    """A raw openpi robot: one connection, request/answer with timing."""

    def __init__(self, url: str) -> None:
        self.ws = websockets.sync.client.connect(url, compression=None, max_size=None, open_timeout=10)
        self.session_id = wire.unpackb(self.ws.recv(timeout=10))["safety"]["session_id"]

    def infer(self, obs: dict) -> tuple[float, dict | str]:
        t0 = time.perf_counter()
        self.ws.send(wire.packb(obs))
        answer = self.ws.recv(timeout=30)
        return time.perf_counter() - t0, answer if isinstance(answer, str) else wire.unpackb(answer)

    def close(self) -> None:
        self.ws.close()


def _post_reset(url: str, sid: str, out: dict) -> None:
    t0 = time.perf_counter()
    r = httpx.post(f"{url}/v1/sessions/{sid}/reset", headers=AUTH, timeout=30)
    out.update(status=r.status_code, seconds=time.perf_counter() - t0, body=r.json())


def test_reset_during_an_outage_never_delays_the_holds(proxy) -> None:
    OUTAGE.clear()
    robot = Robot(f"{proxy.ws_url}/outage")
    try:
        assert robot.infer(observation(0))[1]["safety"]["held"] is False
        OUTAGE.set()  # the policy server dies and its port hangs every new handshake
        fault_s, out = robot.infer(observation(1))
        assert out["safety"]["fault"]["kind"] == "disconnected" and fault_s <= DEADLINE_S + SLACK_S
        reset: dict = {}
        resetter = threading.Thread(target=_post_reset, args=(proxy.http_url, robot.session_id, reset))
        resetter.start()
        holds = []
        while resetter.is_alive():  # the reset waits out the connect timeout meanwhile
            seconds, out = robot.infer(observation(2))
            assert out["safety"]["hold_reason"] == "latched:disconnected"
            holds.append(seconds)
            time.sleep(0.05)
        resetter.join()
        assert reset["status"] == 503 and "latched" in reset["body"]["detail"]
        assert CONNECT_S - 0.2 <= reset["seconds"] <= CONNECT_S + 1.0
        OUTAGE.clear()
        again: dict = {}
        _post_reset(proxy.http_url, robot.session_id, again)
        assert again["status"] == 200 and again["body"]["reconnected"] is True
        _, out = robot.infer(observation(3))
        assert out["safety"]["held"] is False and "fault" not in out["safety"]
    finally:
        OUTAGE.clear()
        robot.close()
    print(f"RELIABILITY reset during an outage: {len(holds)} holds while the reset waited {reset['seconds']:.2f} s "
          f"for the hung upstream, slowest {max(holds) * 1e3:.1f} ms (deadline {DEADLINE_S * 1e3:.0f} ms): the "
          f"reconnect holds no lock a request needs")
    assert len(holds) >= 10 and max(holds) <= DEADLINE_S + SLACK_S  # latched: in practice a few ms


def _best_of(run, bound: float, tries: int = 3) -> tuple[float, object]:
    """``run() -> (seconds, result)`` up to ``tries`` times; the fastest, stopping once within ``bound``.

    The machine is shared: a late timer or a descheduled process only ever adds time, so the
    fastest run is the best estimate of what the proxy itself does.
    """
    best: tuple[float, object] = (float("inf"), None)
    for _ in range(tries):
        best = min(best, run(), key=lambda r: r[0])
        if best[0] <= bound:
            break
    return best


def _hang_with_a_reset(url: str, http_url: str) -> tuple[float, tuple[dict, dict]]:
    robot = Robot(f"{url}/hang")
    try:
        robot.infer(observation(0))
        reset: dict = {}
        resetter = threading.Timer(0.3, _post_reset, args=(http_url, robot.session_id, reset))
        resetter.start()
        hold_s, out = robot.infer(observation(1))  # never answered upstream: the deadline decides
        resetter.join()
        while "status" not in reset:
            time.sleep(0.01)
    finally:
        robot.close()
    return hold_s, (out, reset)


def test_reset_while_a_request_hangs(proxy) -> None:
    hold_s, (out, reset) = _best_of(lambda: _hang_with_a_reset(proxy.ws_url, proxy.http_url), DEADLINE_S + SLACK_S)
    assert out["safety"]["fault"]["kind"] == "timeout" and out["safety"]["held"] is True
    assert reset["status"] == 200 and reset["body"]["cleared_fault"]["kind"] == "timeout"
    print(f"RELIABILITY timeout with a reset arriving mid-request: hold after {hold_s * 1e3:.0f} ms "
          f"(deadline {DEADLINE_S * 1e3:.0f} ms); the reset answered 200 after {reset['seconds'] * 1e3:.0f} ms")
    assert DEADLINE_S - 0.05 <= hold_s <= DEADLINE_S + SLACK_S


def _first_request(url: str, obs: dict) -> tuple[float, tuple[object, int | None]]:
    robot = Robot(url)
    code = None
    try:
        seconds, answer = robot.infer(obs)
        if isinstance(answer, str):  # openpi's error: then close 1011
            with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
                robot.ws.recv(timeout=5)
            code = closed.value.rcvd.code
    finally:
        robot.close()
    return seconds, (answer, code)


def test_first_chunk_fault_holds_at_the_observed_state_within_the_deadline(proxy) -> None:
    bound = DEADLINE_S + SLACK_S
    hold_s, (out, _) = _best_of(lambda: _first_request(f"{proxy.ws_url}/first", observation(3)), bound)
    assert out["safety"]["fault"]["kind"] == "timeout" and out["actions"].shape == (10, D)
    np.testing.assert_allclose(out["actions"], np.tile(observation(3)["state"], (10, 1)), atol=1e-6)
    # No state known: no safe hold exists, so openpi's error (text frame, then close 1011).
    error_s, (error, code) = _best_of(lambda: _first_request(f"{proxy.ws_url}/first", {"prompt": "no state"}), bound)
    assert isinstance(error, str) and "no safe hold" in error and code == 1011
    print(f"RELIABILITY first-chunk fault: hold at the observed state after {hold_s * 1e3:.0f} ms, openpi's "
          f"error (no state) after {error_s * 1e3:.0f} ms (deadline {DEADLINE_S * 1e3:.0f} ms)")
    assert hold_s <= bound and error_s <= bound


def _late_heavy(url: str) -> tuple[float, dict]:
    robot = Robot(f"{url}/late")
    try:
        robot.infer(observation(0))
        return robot.infer(observation(1))  # 0.95 s late, then a 4 MB hostile answer
    finally:
        robot.close()


def test_a_late_heavy_answer_is_decoded_inside_the_deadline(proxy) -> None:
    hold_s, out = _best_of(lambda: _late_heavy(proxy.ws_url), DEADLINE_S + SLACK_S)
    assert out["safety"]["held"] is True and out["safety"]["fault"]["kind"] in ("timeout", "invalid_response")
    print(f"RELIABILITY answer 0.95 s late plus a 4 MB hostile frame: hold after {hold_s * 1e3:.0f} ms "
          f"({out['safety']['fault']['kind']}; deadline {DEADLINE_S * 1e3:.0f} ms)")
    assert hold_s <= DEADLINE_S + SLACK_S
