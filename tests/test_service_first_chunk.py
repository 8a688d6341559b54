"""Holds never jump (issue 12): a fault before any executed action holds at the robot's own observed
state when the contract names its key, and is otherwise openpi's error (text frame + close 1011).

Real uvicorn proxy, real openpi-client robot, real upstream fixture server.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import websockets.exceptions
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.server import ProxyServer

sys.path.insert(0, str(Path(__file__).parent))
from upstream_fixtures import UpstreamServer

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

H, D = 10, 4
LOWER, UPPER = [0.0, -2.0, 1.0, -1.0], [2.0, 0.0, 3.0, 1.0]  # midpoint [1, -1, 2, 0]: never the answer
ROBOT_STATE = np.array([1.25, -0.5, 2.75, 0.3], dtype=np.float32)  # where the robot is, inside the box


def offset_contract(state_key: str | None) -> Contract:
    return Contract.box(lower=LOWER, upper=UPPER, max_delta=0.1, name="offset", state_key=state_key)


@contextlib.contextmanager
def running(upstream: UpstreamServer, tmp_path: Path, contract: Contract) -> Iterator[ProxyServer]:
    cfile = tmp_path / "offset.json"
    contract.to_json(cfile)
    cfg = ProxyConfig(upstream=upstream.url, port=0, contract=str(cfile), db_path=tmp_path / "proxy.db",
                      upstream_timeout=0.2, first_upstream_timeout=0.2, log_level="warning")
    with ProxyServer(cfg) as srv:
        yield srv


def observation(state: np.ndarray | None = ROBOT_STATE, **extra) -> dict:
    obs = {"prompt": "hold still", **extra}
    if state is not None:
        obs["observation.state"] = state
    return obs


@pytest.fixture
def slow_upstream() -> Iterator[UpstreamServer]:
    with UpstreamServer(horizon=H, dim=D, behavior="slow", delay=1.0) as up:
        yield up


def test_first_chunk_fault_holds_at_the_robots_observed_state(slow_upstream, tmp_path) -> None:
    with running(slow_upstream, tmp_path, offset_contract("observation.state")) as srv:
        policy = WebsocketClientPolicy(srv.ws_url)
        out = policy.infer(observation())
        moved = ROBOT_STATE + np.float32(0.05)
        latched = policy.infer(observation(moved))  # latched: still no executed policy action
        policy._ws.close()
    assert out["safety"]["fault"]["kind"] == "timeout" and out["safety"]["held"] is True
    assert out["actions"].shape == (H, D) and out["actions"].dtype == np.float32  # H from the metadata
    np.testing.assert_allclose(out["actions"], np.tile(ROBOT_STATE, (H, 1)), rtol=0, atol=1e-6)
    assert latched["safety"]["hold_reason"] == "latched:timeout"
    assert np.isfinite(latched["actions"]).all() and latched["actions"].shape == (H, D)
    # Whatever the latched hold is, it is not the contract's midpoint the old rule invented.
    assert not np.allclose(latched["actions"], np.tile([1.0, -1.0, 2.0, 0.0], (H, 1)))


def test_an_in_band_episode_start_holds_at_the_new_observed_state(tmp_path) -> None:
    # After {"reset": True} the previous episode's last action is not where the robot is.
    with UpstreamServer(horizon=H, dim=D) as up:
        contract = Contract.box(lower=-3.0, upper=3.0, max_delta=0.1, dim=D, name="wide", state_key="observation.state")
        with running(up, tmp_path, contract) as srv:
            policy = WebsocketClientPolicy(srv.ws_url)
            first = policy.infer(observation(np.zeros(D, np.float32)))
            assert first["safety"]["held"] is False
            up.behavior, up.delay = "slow", 1.0
            again = policy.infer(observation(reset=True))
            policy._ws.close()
    assert again["safety"]["fault"]["kind"] == "timeout" and again["safety"]["chunk"] == 0
    np.testing.assert_allclose(again["actions"], np.tile(ROBOT_STATE, (H, 1)), rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    ("state_key", "state", "fragment"),
    [(None, ROBOT_STATE, "declares no state_key"),
     ("observation.state", None, "'observation.state'"),
     ("observation.state", np.array([np.nan, 0, 2, 0], np.float32), "'observation.state'")],
    ids=["contract without state_key", "observation without the key", "non-finite state"],
)
def test_first_chunk_fault_without_a_known_state_is_an_openpi_error(
    slow_upstream, tmp_path, state_key, state, fragment
) -> None:
    with running(slow_upstream, tmp_path, offset_contract(state_key)) as srv:
        policy = WebsocketClientPolicy(srv.ws_url)
        with pytest.raises(RuntimeError, match="Error in inference server") as err:
            policy.infer(observation(state))
        with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
            policy._ws.recv(timeout=5)
    message = str(err.value)
    assert "no safe hold" in message and fragment in message and "Traceback" not in message
    assert closed.value.rcvd.code == 1011
