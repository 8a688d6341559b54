"""The three recipes of DESIGN.md, each followed with a throwaway plugin defined in this module.

A monitor family, an enforcement mode and a front door are each written the way the recipe says (one
class, registered where it is defined) and reach every consumer the recipe promises; each fixture
unregisters its plugin, so no other test sees it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.util
import itertools
import json
import math
import socket
import struct
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import json_numpy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safecontract.cli import build_parser
from safecontract.dashboard.observation import ObservationDecoder
from safecontract.proxy import jit
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.enforcement.enforcer import Enforcer
from safecontract.proxy.enforcement.modes import Mode, check_mode, mode_names, register_mode, unregister_mode
from safecontract.proxy.enforcement.numpy_kernels import Limits, clip_chunk
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.monitors.action_stream import ALL_METRICS, MonitorConfig, episode_metrics
from safecontract.proxy.monitors.base import (
    FAMILIES,
    ChunkView,
    MonitorFamily,
    families_for,
    metric_names,
    offline_metrics,
    register,
    unregister,
)
from safecontract.proxy.selection.ranking import select_monitors
from safecontract.proxy.service.app import create_app
from safecontract.proxy.service.components import ProxyService
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.contract_source import load_guard
from safecontract.proxy.service.gateway import SessionGateway, SessionRefused
from safecontract.proxy.service.robot_body import JSON_NUMPY, MSGPACK_NUMPY, RobotBody
from safecontract.proxy.service.robot_session import NoSafeHold
from safecontract.proxy.service.server import ProxyServer
from safecontract.proxy.service.transports import DOORS, FrontDoor, door_class
from safecontract.proxy.service.transports.openpi_ws import OpenpiWsConfig
from safecontract.proxy.service.transports.openvla_rest import OpenvlaRestConfig, OpenvlaRestDoor
from safecontract.proxy.service.transports.streaming import ChunkStream
from safecontract.wire import msgpack_numpy as wire

sys.path.insert(0, str(Path(__file__).parent))
from upstream_fixtures import UpstreamServer

# ====================================================================================================
# ---- the monitor recipe
# The monitor recipe: a family defined in one module (here, this test module) reaches every consumer.
#
# ``TailDisagreement`` is a throwaway family that needs what only the proxy sees: each chunk's
# unexecuted tail and the chunk before it. Registered by a fixture (and removed after it), it is
# (a) streamed by the guard with the compiled backend loaded, (b) computed offline with the same values,
# (c) ranked by monitor selection from chunk records (and reported unavailable from executed actions
# alone), and (d) runs its numpy reference while the compiled kernel runs the action-stream family.
# ====================================================================================================

K, H, D = 4, 10, 3


class TailDisagreement(MonitorFamily):
    """Mean over chunks of max_j |what the previous chunk planned for a step - what this chunk says|,
    over the steps both cover (the previous chunk's unexecuted tail); 0 before any overlap."""

    name = "tail_disagreement"
    metrics = ("tail_disagreement",)
    needs = frozenset({"chunks", "tail"})

    def reset(self) -> None:
        self._sum = 0.0
        self._n = 0

    def update(self, view: ChunkView) -> None:
        if view.previous_raw is None:
            return
        planned = view.previous_raw[view.previous_executed:]
        n = min(planned.shape[0], view.raw.shape[0])
        if n:
            self._sum += float(np.abs(planned[:n] - view.raw[:n]).max(axis=1).mean())
            self._n += 1

    def values(self) -> dict[str, float]:
        return {"tail_disagreement": self._sum / self._n if self._n else 0.0}


@pytest.fixture
def tail_family() -> Iterator[type[MonitorFamily]]:
    register(TailDisagreement)
    try:
        yield TailDisagreement
    finally:
        unregister(TailDisagreement.name)


def _chunks(rng: np.random.Generator, n: int, replan: float) -> list[np.ndarray]:
    """n raw (H, D) chunks along one slow walk, chunk c covering steps cK .. cK+H-1: the executed K steps
    follow the walk exactly, the unexecuted tail is the walk plus N(0, replan) (a plan the next chunk revises)."""
    path = np.cumsum(rng.normal(0, 0.01, size=(n * K + H, D)), axis=0)
    chunks = []
    for c in range(n):
        chunk = path[c * K:c * K + H].copy()
        chunk[K:] += rng.normal(0, replan, size=(H - K, D))
        chunks.append(chunk)
    return chunks


def _by_hand(chunks: list[np.ndarray]) -> float:
    diffs = [np.abs(prev[K:] - cur[:H - K]).max(axis=1).mean() for prev, cur in itertools.pairwise(chunks)]
    return float(np.mean(diffs)) if diffs else 0.0


def test_a_new_family_is_streamed_by_the_guard_and_computed_offline(tail_family) -> None:
    jit.select("numba")  # the compiled backend is loaded: the new family still runs (its numpy reference)
    assert jit.computes("monitor", "action_stream") is True
    assert jit.computes("monitor", tail_family.name) is False
    assert "tail_disagreement" in metric_names() and set(ALL_METRICS) <= set(metric_names())

    chunks = _chunks(np.random.default_rng(0), 6, replan=0.05)
    guard = SafetyGuard(Contract.box(-np.full(D, 5.0), np.full(D, 5.0), 1.0), "clip", backend="numba",
                        executed_steps=K)
    for chunk in chunks:
        _, report = guard.step(chunk)
    expected = _by_hand(chunks)
    assert expected > 0.01
    assert report.monitors["tail_disagreement"] == pytest.approx(expected, rel=1e-12)
    assert report.to_dict()["monitors"]["tail_disagreement"] == pytest.approx(expected, rel=1e-12)
    assert guard.summary()["monitors"]["tail_disagreement"] == pytest.approx(expected, rel=1e-12)

    # (b) offline, from the recorded chunks, with the same definition: equal values
    views = [ChunkView(c[:K], c, step_start=K * i, chunk_index=i) for i, c in enumerate(chunks)]
    offline = offline_metrics(views, guard._monitor_config or MonitorConfig.for_contract(guard.contract))
    assert offline["tail_disagreement"] == report.monitors["tail_disagreement"]
    # (d) the compiled kernel computed the action-stream family meanwhile, and it is right
    executed = np.vstack([c[:K] for c in chunks])
    reference = episode_metrics(executed, MonitorConfig.for_contract(guard.contract))
    for name in ALL_METRICS:
        assert report.monitors[name] == pytest.approx(reference[name], rel=1e-9, abs=1e-12), name
        assert offline[name] == reference[name], name


def _selection_body(rng: np.random.Generator, *, records: bool) -> dict:
    """10 + 10 episodes that differ ONLY in how much each chunk's unexecuted tail is revised by the next
    chunk: the executed steps of both classes are drawn alike."""
    episodes = []
    for i in range(20):
        fail = i % 2 == 0
        chunks = _chunks(rng, 8, replan=0.2 if fail else 0.002)
        if records:
            episodes.append({"success": not fail, "chunks": [c.tolist() for c in chunks], "executed": [K] * 8})
        else:
            episodes.append({"success": not fail, "actions": np.vstack([c[:K] for c in chunks]).tolist()})
    return {"episodes": episodes, "bootstrap": {"resamples": 300, "seed": 0}}


def test_selection_ranks_a_new_family_from_chunk_records(tail_family) -> None:
    body = _selection_body(np.random.default_rng(1), records=True)
    res = select_monitors(body)
    # Only monitors of the chunk overlap separate the classes (the executed steps are drawn alike): the new
    # family and the built-in chunk_consistency share the top, every other monitor ranks below them.
    perfect = [m for m in res["ranking"] if res["monitors"][m]["auroc"] == 1.0]
    assert res["ranking"][:len(perfect)] == perfect
    assert "tail_disagreement" in perfect
    assert set(perfect) <= {"tail_disagreement", *FAMILIES["chunk_consistency"].metrics}
    assert "tail_disagreement" in res["recommended"]["primary"]
    assert set(ALL_METRICS) - {"episode_length"} <= set(res["monitors"])  # the executed stream is in the record
    assert not set(res["excluded"]) & {"tail_disagreement", *ALL_METRICS}
    # The same episodes as executed actions only: the family is unavailable, not computed from invented data.
    actions = select_monitors(_selection_body(np.random.default_rng(1), records=False))
    assert "tail_disagreement" not in actions["monitors"]
    assert "chunks, tail" in actions["excluded"]["tail_disagreement"]
    assert actions["monitors"]["jerk_rms"] == res["monitors"]["jerk_rms"]  # same executed steps, same metric
    assert "tail_disagreement" not in families_for(())
    assert {"action_stream", "tail_disagreement"} <= set(families_for(("chunks", "tail")))


def test_the_family_is_gone_after_its_fixture() -> None:
    assert "tail_disagreement" not in FAMILIES and "tail_disagreement" not in metric_names()


# ====================================================================================================
# ---- the mode recipe
# The mode recipe: a mode defined in one module (here, this test module) enforces through the guard with
# the compiled backend loaded (on the numpy reference: no kernel declares it), is accepted by contract,
# service-config and CLI validation while it is registered and refused once it is not, and keeps the
# enforcer's invariants (no enforced action leaves its bounds or its velocity limit, none is NaN).
# ====================================================================================================

class HalveMode(Mode):
    """A violating chunk goes half as far from the last executed action (its own first row when there is
    none), within clip mode's limits."""

    name = "halve"

    def correct(self, raw: np.ndarray, hist: np.ndarray, lim: Limits) -> np.ndarray:
        start = hist[-1] if len(hist) else raw[0]
        target = (start + 0.5 * (raw - start)).astype(lim.out_dtype).astype(np.float64)
        return clip_chunk(target, hist, lim)


def _helpers(name: str):
    """A sibling test module's helpers (loaded by path: tests/ is not a package)."""
    path = Path(__file__).with_name(f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"_recipe_mode_helpers_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


_enforce, _tiers = _helpers("test_enforce"), _helpers("test_tiers")
PROPS = settings(max_examples=100, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module", autouse=True)
def kernels() -> None:
    """The compiled kernels, loaded (a pinned dependency: a missing numba fails here, loudly)."""
    jit.select("numba")


@pytest.fixture
def halve():
    register_mode(HalveMode)
    yield HalveMode.name
    if HalveMode.name in mode_names():
        unregister_mode(HalveMode.name)


def test_a_mode_of_one_module_enforces_through_the_guard_on_the_numpy_reference(halve: str) -> None:
    c = Contract.box(-1.0, 1.0, 1.0, dim=2)
    assert jit.ready() and jit.computes("mode", "clip") and not jit.computes("mode", halve)
    guard = SafetyGuard(c, halve, backend="numba")
    first = np.array([[0.0, 0.0], [0.25, 0.125]])
    out, rep = guard.step(first)  # compliant: passes bit-identical, as in every mode
    np.testing.assert_array_equal(out, first)
    assert rep.mode == halve and rep.modified_steps == 0 and not rep.held
    # Joint 0 jumps past its bound (1.75 > 1, a delta of 1.25 > 1): the chunk goes half as far from the
    # last executed action (0.25, 0.125), binary fractions so that the expected values are exact.
    out, rep = guard.step(np.array([[0.5, 0.25], [1.75, 0.375]]))
    np.testing.assert_array_equal(out, [[0.375, 0.1875], [1.0, 0.25]])
    assert rep.modified_steps == 2 and not rep.held and rep.violation_counts == {"bounds": 1, "velocity": 1}
    clip = SafetyGuard(c, "clip", backend="numba")
    clip.step(first)
    np.testing.assert_array_equal(clip.step(np.array([[0.5, 0.25], [1.75, 0.375]]))[0], [[0.5, 0.25], [1.0, 0.375]])
    # The compiled path declines the mode it does not compute, and the numpy enforcer gives the same.
    assert Enforcer(c, halve, backend="numba").enforce_fast(first, 1, 0) is None
    assert Enforcer(c, "clip", backend="numba").enforce_fast(first, 1, 0) is not None
    ref = Enforcer(c, halve, backend="numpy")
    ref.enforce(first)
    np.testing.assert_array_equal(ref.enforce(np.array([[0.5, 0.25], [1.75, 0.375]])).actions, out)


def test_validation_accepts_the_mode_while_registered_and_refuses_it_after(halve: str, capsys) -> None:
    c = Contract.box(-1.0, 1.0, 1.0, dim=2, name="recipe")
    cli = ["proxy", "--upstream", "ws://127.0.0.1:9", "--mode", halve]
    assert check_mode(halve) == halve and halve in mode_names()
    assert load_guard(c.to_dict(), mode=halve, exec_steps=None)[1].mode == halve  # a stored contract, guarded
    assert ProxyConfig(upstream="ws://127.0.0.1:9", mode=halve).mode == halve
    assert build_parser().parse_args(cli).mode == halve
    assert Enforcer(c, halve).mode == halve

    unregister_mode(halve)
    assert halve not in mode_names()
    for make in (lambda: SafetyGuard(c, halve), lambda: Enforcer(c, halve),
                 lambda: load_guard(c.to_dict(), mode=halve, exec_steps=None), lambda: check_mode(halve)):
        with pytest.raises(ValueError, match="unknown enforcement mode 'halve'; choose one of monitor, clip"):
            make()
    with pytest.raises(ValueError, match="--mode must be one of monitor, clip, scale, reject, got 'halve'"):
        ProxyConfig(upstream="ws://127.0.0.1:9", mode=halve)
    with pytest.raises(SystemExit):
        build_parser().parse_args(cli)
    assert "invalid choice: 'halve'" in capsys.readouterr().err


@PROPS
@given(seed=st.integers(0, 2**32 - 1), dtype=st.sampled_from([np.float64, np.float32]),
       backend=st.sampled_from(["numpy", "numba"]))
def test_no_halved_action_leaves_its_bounds_or_velocity(halve: str, seed: int, dtype, backend: str) -> None:
    contract, chunks, k = _enforce.random_case(seed, dtype=dtype, max_dim=8)
    e = Enforcer(contract, halve, executed_steps=k, backend=backend)
    results, step = [], 0
    for i, ch in enumerate(chunks):
        results.append(e.enforce(ch, i, step))
        step += len(ch) if k is None else min(k, len(ch))
    for raw, res, pred in zip(chunks, results, _enforce.executed_stream(results, k), strict=True):
        assert res.actions.shape == raw.shape and res.actions.dtype == _enforce.expected_dtype(contract, dtype)
        _enforce.check_hard_limits(contract, res.actions, pred)
        assert not res.held


@PROPS
@given(seed=st.integers(0, 2**32 - 1), bad=st.sampled_from(["nan", "inf", "-inf"]))
def test_a_non_finite_chunk_is_held_in_the_new_mode_too(halve: str, seed: int, bad: str) -> None:
    contract, chunks, k = _enforce.random_case(seed)
    e = Enforcer(contract, halve, executed_steps=k, backend="numba")
    e.enforce(chunks[0], 0, 0)
    last = e.last_action
    ch = chunks[-1].copy()
    rng = np.random.default_rng(seed)
    t, j = int(rng.integers(len(ch))), int(rng.integers(contract.dim))
    ch[t, j] = float(bad)
    res = e.enforce(ch, 1, 100)
    assert res.held and res.hold_reason.startswith("non_finite") and np.isfinite(res.actions).all()
    assert all((a == last).all() for a in res.actions)
    assert [(v.kind, v.index, v.joint) for v in res.violations] == [("non_finite", t, j)]
    assert res.violations[0].magnitude == math.inf


@PROPS
@given(stream=_tiers.chunks, s0=st.tuples(st.floats(-50, 60), st.floats(-50, 60)))
def test_no_action_the_guard_sends_in_the_new_mode_leaves_its_hard_bounds(halve: str, stream, s0) -> None:
    # test_tiers' guard-level invariant (spikes, far jumps, NaN; a robot state anywhere), compiled backend loaded
    c = _tiers.two_tier()
    guard = SafetyGuard(c, halve, executed_steps=3, backend="numba")
    state = np.array(s0)
    prev = None
    for h, seed, kind in stream:
        out, _ = guard.step(_tiers._chunk(h, seed, kind, np.clip(state, 0, 10)), current_state=state)
        assert np.isfinite(out).all() and (out >= c.lower).all() and (out <= c.upper).all()
        k = min(3, out.shape[0])
        seq = out[:k] if prev is None else np.vstack([prev, out[:k]])
        assert (np.abs(np.diff(seq, axis=0)) <= c.max_delta).all()
        prev = out[k - 1:k]


# ====================================================================================================
# ---- the transport recipe
# The front-door recipe (proxy/service/transports/__init__.py), followed with a throwaway door.
#
# ``TcpMsgpackDoor`` below is a whole front door written the way the recipe says: a config section, one
# ``FrontDoor`` class with a server of its own (length-prefixed msgpack-numpy frames over TCP), one entry
# in ``DOORS``. The service starts and stops it through its lifespan (a real uvicorn server, ProxyServer)
# and it serves a robot against a real openpi upstream, with the guard enforcing. The streaming seam
# (``ChunkStream``: observations in, chunks polled) and the dashboard's decoding by codec are tested here too.
# ====================================================================================================

H, D = 10, 4
_LEN = struct.Struct(">I")


# ---------------------------------------------------------------------- the throwaway door


@dataclass(frozen=True)
class TcpMsgpackConfig:
    """Robots on a TCP port of the door's own: 4-byte big-endian length, then a msgpack-numpy map."""

    host: str = "127.0.0.1"
    port: int = 0


class TcpMsgpackDoor(FrontDoor):
    """A server of its own (``start`` / ``stop``); relays to the service's upstream (no connector)."""

    section = TcpMsgpackConfig
    lifecycle: ClassVar[list[str]] = []  # what the service called, in order (class-wide: the app builds it)

    def __init__(self, section: TcpMsgpackConfig, gateway: SessionGateway) -> None:
        super().__init__(section, gateway)
        self.port = 0
        self._server: asyncio.Server | None = None
        self._robots: dict[Any, asyncio.StreamWriter] = {}  # session -> its connection

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._serve, self.config.host, self.config.port)
        self.port = self._server.sockets[0].getsockname()[1]
        self.lifecycle.append("start")

    async def stop(self) -> None:
        self.lifecycle.append("stop")
        if self._server is not None:
            self._server.close()
        for session, writer in list(self._robots.items()):
            await session.close("proxy shutdown")
            writer.close()
        await super().stop()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        host, port = writer.get_extra_info("peername")[:2]
        try:
            session = await self.open_session(authorization=None, path="/", peer=f"{host}:{port}", surface="tcp")
        except SessionRefused as exc:
            await _send(writer, {"error": exc.message})
            writer.close()
            return
        self._robots[session] = writer
        reason = "robot disconnected"
        try:
            await _send(writer, session.hello())
            while True:
                try:
                    data = await reader.readexactly(_LEN.unpack(await reader.readexactly(_LEN.size))[0])
                except asyncio.IncompleteReadError:
                    return
                t0 = asyncio.get_running_loop().time()
                obs = wire.unpackb(data)
                wanted = {k: obs[k] for k in ("reset", session.state_key) if k is not None and k in obs}
                try:
                    answer = await session.answer(wanted, RobotBody(MSGPACK_NUMPY, data), received_at=t0)
                except NoSafeHold as exc:
                    await _send(writer, {"error": str(exc)})
                    return
                await _send(writer, answer.response)
                session.after_send(answer)
        finally:
            self._robots.pop(session, None)
            if session.state.state == "active":
                await session.close(reason)
            writer.close()


async def _send(writer: asyncio.StreamWriter, message: Any) -> None:
    data = wire.packb(message)
    writer.write(_LEN.pack(len(data)) + data)
    await writer.drain()


def _recv(sock: socket.socket) -> Any:
    def exactly(n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            piece = sock.recv(n - len(buf))
            if not piece:
                raise ConnectionError("closed")
            buf += piece
        return buf

    return wire.unpackb(exactly(_LEN.unpack(exactly(_LEN.size))[0]))


@pytest.fixture
def tcp_door() -> Iterator[type[TcpMsgpackDoor]]:
    """The door registered in the one table for this test, and unregistered after it."""
    DOORS["tcp_msgpack"] = TcpMsgpackDoor
    TcpMsgpackDoor.lifecycle = []
    try:
        yield TcpMsgpackDoor
    finally:
        del DOORS["tcp_msgpack"]
    assert TcpMsgpackDoor not in DOORS.values()


@pytest.fixture
def contract_file(tmp_path: Path) -> Path:
    path = tmp_path / "box.json"
    Contract.box(lower=-1.0, upper=1.0, max_delta=10.0, dim=D, name="box").to_json(path)
    return path


def _config(upstream: UpstreamServer, tmp_path: Path, contract_file: Path | None, doors: tuple[Any, ...],
            **kw: Any) -> ProxyConfig:
    return ProxyConfig(upstream=upstream.url, doors=doors, port=0,
                       contract=str(contract_file) if contract_file else None, db_path=tmp_path / "p.db",
                       log_level="warning", upstream_timeout=2.0, first_upstream_timeout=2.0, **kw)


def test_a_door_defined_in_one_module_is_started_and_stopped_by_the_service_and_serves_a_robot(
        tcp_door, contract_file, tmp_path) -> None:
    with UpstreamServer(horizon=H, dim=D, behavior="oob") as up:
        cfg = _config(up, tmp_path, contract_file, (OpenpiWsConfig(), TcpMsgpackConfig()))
        with ProxyServer(cfg) as srv:
            door = next(d for d in srv.service.doors if isinstance(d, TcpMsgpackDoor))
            assert tcp_door.lifecycle == ["start"] and door.port > 0
            request = {"state": np.zeros(D, np.float32), "prompt": "push"}
            with socket.create_connection(("127.0.0.1", door.port), timeout=5) as sock:
                hello = _recv(sock)
                frame = wire.packb(request)
                sock.sendall(_LEN.pack(len(frame)) + frame)
                response = _recv(sock)
                sid = hello["safety"]["session_id"]
                assert srv.service.registry.get(sid).state == "active"
            # The robot's bytes reached the upstream verbatim; its chunk came back enforced.
            assert up.raw_requests[-1] == frame
            safety = response["safety"]
            assert hello["safety"]["mode"] == "clip" and safety["session_id"] == sid
            assert safety["raw_actions"][:, 0].max() == pytest.approx(5.0)  # the upstream's out-of-bounds joint
            assert response["actions"].shape == (H, D) and np.all(response["actions"][:, 0] == 1.0)  # clipped
            assert safety["violation_counts"]["bounds"] == H and not safety["held"]
            staying = socket.create_connection(("127.0.0.1", door.port), timeout=5)  # a robot still there at the end
            second = _recv(staying)["safety"]["session_id"]
            assert srv.service.gateway.live(second) is not None
        # Stopped by the lifespan: its port is closed and the robot still connected had its session ended.
        with staying:
            assert tcp_door.lifecycle == ["start", "stop"]
            assert srv.service.registry.get(second).end_reason == "proxy shutdown"
            assert staying.recv(1) == b""  # the door closed its connection
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", door.port), timeout=1).close()


def test_doors_are_config_sections_looked_up_in_the_one_table(tmp_path) -> None:
    assert DOORS["openpi_ws"].section is OpenpiWsConfig and door_class(OpenvlaRestConfig("http://x")) is OpenvlaRestDoor
    assert ProxyConfig(upstream="ws://x").doors == (OpenpiWsConfig(),)
    with pytest.raises(ValueError, match="no front door enabled"):
        ProxyConfig(upstream="ws://x", doors=())
    with pytest.raises(ValueError, match="enabled twice: openpi_ws"):
        ProxyConfig(upstream="ws://x", doors=(OpenpiWsConfig(), OpenpiWsConfig()))
    with pytest.raises(ValueError, match="no front door in the table takes a TcpMsgpackConfig"):
        ProxyConfig(upstream="ws://x", doors=(TcpMsgpackConfig(),))  # not registered
    with pytest.raises(ValueError, match="--openvla-upstream must be an http"):
        OpenvlaRestConfig(upstream="ws://x")


def test_the_command_line_maps_its_flags_onto_door_sections() -> None:
    from safecontract.commands.proxy import doors_from_args

    assert doors_from_args(argparse.Namespace(openvla_upstream=None)) == (OpenpiWsConfig(),)
    assert doors_from_args(argparse.Namespace(openvla_upstream="http://h:1")) == (
        OpenpiWsConfig(), OpenvlaRestConfig(upstream="http://h:1"))


def test_only_one_door_may_take_uvicorns_websocket_hook(tmp_path) -> None:
    @dataclass(frozen=True)
    class OtherWsConfig:
        pass

    class OtherWsDoor(FrontDoor):
        section = OtherWsConfig
        ws_protocol = staticmethod(lambda **kw: None)

    DOORS["other_ws"] = OtherWsDoor
    try:
        cfg = ProxyConfig(upstream="ws://x", doors=(OpenpiWsConfig(), OtherWsConfig()), db_path=tmp_path / "p.db")
        with pytest.raises(ValueError, match="more than one front door wants uvicorn's WebSocket hook"):
            create_app(cfg)
    finally:
        del DOORS["other_ws"]


# ---------------------------------------------------------------------- the streaming seam


@contextlib.asynccontextmanager
async def _session(up: UpstreamServer, tmp_path: Path, contract_file: Path | None):
    service = ProxyService(_config(up, tmp_path, contract_file, (OpenpiWsConfig(),)))
    service.start()
    session = await service.gateway.open(authorization=None, path="/", peer="test:0", surface="test")
    try:
        yield session
    finally:
        await session.close("test over")
        await service.gateway.aclose()
        service.stop()


def _robot_request(i: int) -> tuple[dict[str, Any], RobotBody]:
    return {}, RobotBody(MSGPACK_NUMPY, wire.packb({"i": i, "state": np.zeros(D, np.float32)}))


def test_chunk_stream_forwards_the_newest_observation_once_the_robot_took_the_last_chunk(
        contract_file, tmp_path) -> None:
    async def main(up: UpstreamServer) -> None:
        async with _session(up, tmp_path, contract_file) as session:
            stream = ChunkStream(session)
            assert await stream.poll(0.05) is None  # nothing offered: an empty poll
            stream.offer(*_robot_request(1))
            first, received_at = await stream.poll(5.0)
            assert np.all(first.response["actions"][:, 0] == 1.0)  # enforced: the oob joint clipped
            stream.offer(*_robot_request(2))
            stream.offer(*_robot_request(3))  # replaces 2, which never goes upstream
            assert await stream.poll(0.2) is None and len(up.raw_requests) == 1  # one chunk outstanding
            stream.after_send(first, received_at=received_at)
            second, _ = await stream.poll(5.0)
            assert stream.dropped == 1 and [r["i"] for r in up.requests] == [1, 3]
            assert second.response["safety"]["chunk"] == first.response["safety"]["chunk"] + 1
            stream.after_send(second)
            up.behavior = "die"  # a watchdog fault still reaches the robot: a hold, with the fault
            stream.offer(*_robot_request(4))
            hold, _ = await stream.poll(5.0)
            assert hold.response["safety"]["held"] and hold.response["safety"]["fault"]["kind"] == "disconnected"
            np.testing.assert_array_equal(hold.response["actions"][0], second.response["actions"][-1])
            stream.after_send(hold)
            stream.offer(*_robot_request(5))  # latched: a hold without contacting the upstream
            latched, _ = await stream.poll(5.0)
            assert latched.response["safety"]["hold_reason"].startswith("latched:")
            await stream.close()

    with UpstreamServer(horizon=H, dim=D, behavior="oob") as up:
        asyncio.run(main(up))


def test_chunk_stream_raises_no_safe_hold_on_the_poll(contract_file, tmp_path) -> None:
    async def main(up: UpstreamServer) -> None:
        async with _session(up, tmp_path, contract_file) as session:
            stream = ChunkStream(session)
            stream.offer(*_robot_request(1))  # the first request faults and nothing was executed: no safe hold
            with pytest.raises(NoSafeHold):
                await stream.poll(5.0)
            await stream.close()

    with UpstreamServer(horizon=H, dim=D, behavior="die") as up:
        asyncio.run(main(up))


# ---------------------------------------------------------------------- bodies with their codec


def test_the_dashboard_decodes_observation_bodies_by_their_codec() -> None:
    image = np.full((8, 6, 3), 7, np.uint8)
    decoder = ObservationDecoder()
    frames, state = decoder.decode(RobotBody(MSGPACK_NUMPY, wire.packb(
        {"observation.image": image, "observation.state": np.arange(3.0)})).event_value())
    assert frames["observation.image"].shape == (8, 6, 3) and state.tolist() == [0.0, 1.0, 2.0]
    openvla = json_numpy.dumps({"image": image, "instruction": "pick"}).encode()  # deploy.py's robot body
    frames, state = decoder.decode({"codec": JSON_NUMPY, "bytes": openvla})
    np.testing.assert_array_equal(frames["image"], image)
    assert state is None
    double = json.dumps({"encoded": openvla.decode()}).encode()  # deploy.py's double-encoded form
    assert "image" in decoder.decode({"codec": JSON_NUMPY, "bytes": double})[0]
    assert decoder.decode({"codec": "protobuf", "bytes": b"\x08\x03"}) == ({}, None)  # unknown: skipped
    assert decoder.decode({"codec": MSGPACK_NUMPY, "bytes": openvla}) == ({}, None)  # wrong codec: an error
    assert (decoder.decoded, decoder.skipped, decoder.errors) == (3, 1, 1)



# ---- a fitted family that reads the robot's observation, through the guard and through the proxy


class ObservedOffset(MonitorFamily):
    """Throwaway fitted family: the largest |obs[key] - centre| seen, with key and centre fitted."""

    name = "observed_offset"
    metrics = ("observed_offset",)
    needs = frozenset({"observation"})

    def reset(self) -> None:
        self._worst = 0.0

    @classmethod
    def fit(cls, episodes, config, *, observation_keys=None, seed=0):
        key = observation_keys[0]
        seen = np.concatenate([[v.observation[key] for v in ep] for ep in episodes])
        return {"observation_keys": [key], "centre": seen.mean(axis=0).tolist()}

    def observation_keys(self) -> tuple[str, ...]:
        return () if self.params is None else tuple(self.params["observation_keys"])

    def update(self, view: ChunkView) -> None:
        if self.params is None or view.observation is None:
            return  # not fitted, or nothing observed: no evidence
        key = self.params["observation_keys"][0]
        if key in view.observation:
            offset = np.abs(view.observation[key] - np.asarray(self.params["centre"])).max()
            self._worst = max(self._worst, float(offset))

    def values(self) -> dict[str, float]:
        return {"observed_offset": self._worst}


@pytest.fixture
def offset_family() -> Iterator[type[MonitorFamily]]:
    register(ObservedOffset)
    try:
        yield ObservedOffset
    finally:
        unregister(ObservedOffset.name)


def _fitted_offset_contract() -> Contract:
    key = "observation.environment_state"
    reference = [[ChunkView(np.zeros((2, D)), np.zeros((4, D)), observation={key: np.full(3, c)})
                  for c in (1.0, 3.0)]]
    params = ObservedOffset.fit(reference, MonitorConfig(), observation_keys=[key])
    assert params == {"observation_keys": [key], "centre": [2.0, 2.0, 2.0]}
    return Contract.box(lower=-1.0, upper=1.0, max_delta=10.0, dim=D, name="box",
                        metadata={"monitor_params": {"observed_offset": params}})


def test_a_fitted_family_reads_the_observation_keys_it_names_through_the_guard(offset_family) -> None:
    contract = Contract.from_dict(json.loads(json.dumps(_fitted_offset_contract().to_dict())))  # a stored one
    guard = SafetyGuard(contract, "clip", backend="numba")
    assert guard.observation_keys == ("observation.environment_state",)
    key = guard.observation_keys[0]
    _, report = guard.step(np.zeros((4, D)), observation={key: np.array([2.0, 2.5, 2.0])})
    assert report.monitors["observed_offset"] == pytest.approx(0.5)
    _, report = guard.step(np.zeros((4, D)))  # nothing observed: no new evidence, nothing invented
    assert report.monitors["observed_offset"] == pytest.approx(0.5)
    _, report = guard.step(np.zeros((4, D)), observation={key: np.array([-1.0, 2.0, 2.0])})
    assert report.monitors["observed_offset"] == pytest.approx(3.0)
    unfitted = SafetyGuard(Contract.box(lower=-1.0, upper=1.0, max_delta=10.0, dim=D), "clip")
    assert unfitted.observation_keys == ()
    assert unfitted.step(np.zeros((4, D)), observation={key: np.zeros(3)})[1].monitors["observed_offset"] == 0.0


def test_the_proxy_hands_a_fitted_family_the_robots_observation(offset_family, tmp_path) -> None:
    import websockets.sync.client

    path = tmp_path / "fitted.json"
    _fitted_offset_contract().to_json(path)
    key = "observation.environment_state"
    with UpstreamServer(horizon=H, dim=D) as up:
        with ProxyServer(_config(up, tmp_path, path, (OpenpiWsConfig(),))) as srv:
            with websockets.sync.client.connect(srv.ws_url, compression=None, max_size=None) as ws:
                sid = wire.unpackb(ws.recv(timeout=10))["safety"]["session_id"]
                sent = []
                for value in (2.25, 6.0, 2.0):
                    ws.send(wire.packb({key: np.full(3, value), "state": np.zeros(D, np.float32)}))
                    sent.append(wire.unpackb(ws.recv(timeout=10))["safety"])
            # Each response carries the monitoring observed through the chunk before it (none before the first).
            assert sent[0]["monitors"] == {}
            assert [s["monitors"]["observed_offset"] for s in sent[1:]] == [pytest.approx(0.25), pytest.approx(4.0)]
            assert srv.service.registry.get(sid).last_report["monitors"]["observed_offset"] == pytest.approx(4.0)
            assert up.requests[-1][key].tolist() == [2.0, 2.0, 2.0]  # the upstream got the robot's frame as sent
