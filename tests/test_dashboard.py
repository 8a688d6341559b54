"""The Rerun dashboard sink: recorded .rrd contents, CLI specs, and that it never blocks the relay.

Recordings are read back with Rerun's own API (``rerun.chunk.RrdReader`` via
``safecontract.dashboard.readback``) and compared with what was published on a real EventBus,
with chunk reports from a real SafetyGuard.
"""

from __future__ import annotations

import argparse
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from safecontract.dashboard import layout as L
from safecontract.dashboard.cli_args import add_rerun_arguments, start_sink_from_args
from safecontract.dashboard.outputs import OutputSpec, spawn_viewer_command, web_viewer_command, web_viewer_url
from safecontract.dashboard.readback import read_recording
from safecontract.dashboard.sink import RerunSink
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.service.events import EventBus

H, K, D = 8, 4, 3
JOINTS = ["waist", "shoulder", "elbow"]


def demo_guard(seed: int = 0) -> SafetyGuard:
    rng = np.random.default_rng(seed)
    demos = [np.cumsum(rng.normal(0.0, 0.01, (200, D)), axis=0) for _ in range(20)]
    # A robot envelope of +-1 (as a real arm has): without it the hard tier comes from the demos' own
    # range, which held-out random walks exceed, and the episode alarm would rest on that.
    envelope = (np.full(D, -1.0), np.full(D, 1.0))
    return SafetyGuard.from_demos(demos, mode="clip", executed_steps=K, joint_names=JOINTS, envelope=envelope)


class RelayLike:
    """Publishes what the relay publishes for one session (same payloads, same order) and keeps
    the ground truth: executed raw/enforced steps on the session-global step axis, violations."""

    def __init__(self, bus: EventBus, sid: str, guard: SafetyGuard, *, bounds_in_start: bool) -> None:
        self.bus, self.sid, self.guard = bus, sid, guard
        self.bounds_in_start = bounds_in_start
        self.global_step = 0
        self.raw: dict[int, np.ndarray] = {}
        self.enforced: dict[int, np.ndarray] = {}
        self.violations = 0
        self.marker_steps: list[tuple[str, int, int]] = []
        self.p_values = 0
        self.alarms = 0
        self.holds = 0
        self.thresholds: set[float] = set()
        self.rng = np.random.default_rng(sum(map(ord, sid)))
        self.level = np.zeros(D)

    def start(self) -> None:
        c = self.guard.contract
        payload = {
            "contract": c.name, "contract_version": 1, "mode": "clip", "exec_steps": K,
            "upstream": "ws://127.0.0.1:1", "peer": "127.0.0.1:2", "path": "/", "monitor_only": False,
            "upstream_metadata": {"action_horizon": H},
        }
        if self.bounds_in_start:
            payload["contract_bounds"] = {"lower": c.lower.tolist(), "upper": c.upper.tolist(), "joint_names": JOINTS}
        self.bus.publish("session_start", self.sid, payload)

    def _record(self, raw: np.ndarray | None, enforced: np.ndarray, k: int) -> None:
        for i in range(k):
            if raw is not None:
                self.raw[self.global_step + i] = np.asarray(raw[i], dtype=np.float64)
            self.enforced[self.global_step + i] = np.asarray(enforced[i], dtype=np.float64)
        self.global_step += k

    def chunk(self, *, spike: float | None = None) -> None:
        raw = self.level + np.cumsum(self.rng.normal(0.0, 0.005, (H, D)), axis=0)
        self.level = raw[K - 1].copy()  # the policy's trajectory continues from the executed part
        if spike is not None:
            raw[1:K, 0] = spike  # out of bounds, velocity jumps, and tiny p-values (drives the CUSUM)
        enforced, report = self.guard.step(raw)
        d = report.to_dict()
        start = self.global_step
        self._record(raw, enforced, report.executed_steps)
        self.p_values += len(d["p_values"])
        self.thresholds.add(d["detector"]["threshold"])
        self.bus.publish("chunk", self.sid, {
            "chunk": report.chunk, "raw": raw, "enforced": enforced, "report": d,
            "proxy_timing": {"upstream_ms": 1.0, "guard_ms": report.guard_us / 1e3, "total_ms": 1.5}, "fault": None,
        })
        if report.violations:
            listed = [v.to_dict() for v in report.violations[:64]]
            assert len(report.violations) <= 64  # the ground truth below counts listed = all
            self.violations += len(listed)
            # A violation is reported for any of the H raw steps (executed or not), at its chunk index.
            self.marker_steps += [(v["kind"], start + v["index"], v["joint"]) for v in listed]
            self.bus.publish("violation", self.sid, {
                "chunk": report.chunk, "step_start": report.step_start, "counts": d["violation_counts"],
                "total": len(report.violations), "violations": listed, "truncated": False,
            })
        if report.alarm:
            self.alarms += 1
            self.bus.publish("alarm", self.sid, {"chunk": report.chunk, "source": "detector", "detector": d["detector"],
                                                 "message": "change detector alarm"})

    def fault(self) -> None:
        self.bus.publish("fault", self.sid, {"chunk": 99, "kind": "timeout", "message": "no answer", "upstream": "ws://127.0.0.1:1"})
        self.bus.publish("alarm", self.sid, {"chunk": 99, "source": "fault", "detector": None,
                                             "message": "timeout: no answer"})
        self.alarms += 1
        chunk, report = self.guard.hold(H, "fault:timeout", fault={"kind": "timeout"})
        d = report.to_dict()
        self._record(None, chunk, report.executed_steps)
        self.bus.publish("chunk", self.sid, {
            "chunk": report.chunk, "raw": None, "enforced": chunk, "report": d,
            "proxy_timing": {"upstream_ms": 0.0, "guard_ms": 0.01, "total_ms": 0.02}, "fault": {"kind": "timeout"},
        })
        self.bus.publish("hold", self.sid, {"chunk": report.chunk, "reason": "fault:timeout", "source": "fault"})
        self.holds += 1

    def reset(self, episode: int) -> None:
        self.guard.reset()
        self.bus.publish("reset", self.sid, {"cleared_fault": {"kind": "timeout"}, "reconnected": True,
                                             "episode": episode})

    def inband_reset(self) -> None:
        self.guard.reset()  # the relay's obs["reset"] path: no event, the guard's counters restart

    def outcome(self, success: bool, coverage: float, episode: int) -> None:
        self.bus.publish("outcome", self.sid, {"success": success, "steps": self.global_step, "coverage": coverage,
                                               "episode": episode})

    def end(self) -> None:
        self.bus.publish("session_end", self.sid, {
            "reason": "robot disconnected", "chunks": 0, "holds": self.holds, "violations": self.violations,
            "alarms": self.alarms, "faulted": False, "duration_s": 1.0, "summary": self.guard.summary(),
        })


def _run_two_sessions(bus: EventBus) -> tuple[RelayLike, RelayLike]:
    a = RelayLike(bus, "sessA", demo_guard(0), bounds_in_start=True)
    b = RelayLike(bus, "sessB", demo_guard(1), bounds_in_start=False)
    a.start()
    b.start()
    for i in range(10):  # interleaved sessions, as on a busy proxy
        a.chunk(spike=5.0 if i in (2, 3, 4, 5, 6) else None)
        b.chunk(spike=-3.0 if i == 7 else None)
    a.fault()
    a.reset(episode=1)
    for _ in range(4):
        a.chunk()
    a.outcome(True, 0.93, episode=1)
    b.inband_reset()
    for i in range(3):
        b.chunk(spike=4.0 if i == 1 else None)
    a.end()
    b.end()
    return a, b


@pytest.fixture(scope="module", params=["process", "thread"])
def recorded(request: pytest.FixtureRequest,
             tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, RelayLike, RelayLike, dict]:
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    bus = EventBus()
    # Session B's bounds come from the constructor (no contract_bounds in its events).
    contract_b = demo_guard(1).contract
    sink = RerunSink(bus, [OutputSpec("save", str(path))], contract=contract_b, joint_names=JOINTS,
                     isolation=request.param).start()
    a, b = _run_two_sessions(bus)
    sink.close()
    stats = sink.stats()
    return read_recording(path), a, b, stats


def test_recording_has_the_session_trees(recorded) -> None:
    rec, _a, _b, stats = recorded
    assert stats["dropped"] == 0 and stats["errors"] == 0
    for sid in ("sessA", "sessB"):
        root = L.session_root(sid)
        for name in JOINTS:
            assert f"{root}/actions/{name}" in rec
        for entity in ("detector/p_value", "detector/cusum", "timing", "log", "events/episode", "violations/bounds"):
            assert f"{root}/{entity}" in rec, entity
        monitors = [e for e in rec if e.startswith(f"{root}/monitors/")]
        assert len(monitors) >= 10  # the guard's streaming monitor set
        assert len([e for e in rec if e.startswith(root)]) <= L.MAX_ACTION_ENTITIES + L.MAX_MONITOR_ENTITIES + 18
    root = L.session_root("sessA")
    for entity in ("events/hold", "events/fault", "events/alarm", "outcome", "detector/alarms"):
        assert f"{root}/{entity}" in rec, entity


@pytest.mark.parametrize("which", ["a", "b"])
def test_logged_actions_match_published_and_stay_in_bounds(recorded, which: str) -> None:
    rec, a, b, _ = recorded
    pub = a if which == "a" else b
    root = L.session_root(pub.sid)
    lower, upper = pub.guard.contract.lower, pub.guard.contract.upper
    for j, name in enumerate(JOINTS):
        rows = rec[f"{root}/actions/{name}"]
        # One row per executed step on a global step axis that keeps counting across episodes.
        assert rows.steps == sorted(pub.enforced), name
        vals = rows.values()
        raw, enf, lo, hi = vals[:, 0], vals[:, 1], vals[:, 2], vals[:, 3]
        np.testing.assert_allclose(lo, lower[j])
        np.testing.assert_allclose(hi, upper[j])
        assert np.all(enf >= lo - 1e-9) and np.all(enf <= hi + 1e-9)
        np.testing.assert_allclose(enf, [pub.enforced[s][j] for s in rows.steps])
        for s, r in zip(rows.steps, raw, strict=True):
            if s in pub.raw:
                assert r == pytest.approx(pub.raw[s][j])
            else:
                assert np.isnan(r)  # hold chunk: no raw actions


def test_violations_markers_and_log_entries_match(recorded) -> None:
    rec, a, b, _ = recorded
    for pub in (a, b):
        root = L.session_root(pub.sid)
        assert pub.violations > 0
        markers = sum(len(rows) for e, rows in rec.items() if e.startswith(f"{root}/violations/"))
        assert markers == pub.violations
        log = rec[f"{root}/log"]
        entries = [t for t in log.texts if t.startswith("violation ")]
        assert len(entries) == pub.violations
        assert all(lv == "WARN" for t, lv in zip(log.texts, log.levels, strict=True) if t.startswith("violation "))
        # Each marker sits on the session-global step of the violating raw action, at its joint index.
        logged = sorted(
            (e.rsplit("/", 1)[1], s, int(joint))
            for e, rows in rec.items() if e.startswith(f"{root}/violations/")
            for s, (joint,) in zip(rows.steps, rows.scalars, strict=True)
        )
        assert logged == sorted(pub.marker_steps)


def test_detector_monitors_outcome_and_faults(recorded) -> None:
    rec, a, _b, _ = recorded
    root = L.session_root("sessA")
    assert len(rec[f"{root}/detector/p_value"]) == a.p_values
    p = rec[f"{root}/detector/p_value"].values()[:, 0]
    assert np.all((p >= 0) & (p <= 1))
    cusum = rec[f"{root}/detector/cusum"].values()
    assert set(np.round(cusum[:, 1], 9)) == {round(t, 9) for t in a.thresholds}
    assert a.alarms >= 2  # the spikes drive the CUSUM over its threshold, plus the fault alarm
    assert len(rec[f"{root}/events/alarm"]) == a.alarms
    assert len(rec[f"{root}/events/hold"]) == 1 and len(rec[f"{root}/events/fault"]) == 1
    log = rec[f"{root}/log"]
    errors = [t for t, lv in zip(log.texts, log.levels, strict=True) if lv == "ERROR"]
    assert any(t.startswith("FAULT timeout") for t in errors) and any(t.startswith("HOLD (fault)") for t in errors)
    assert sum(t.startswith("ALARM") for t in log.texts) == a.alarms
    # Episodes on the timeline: session start and the reset (A); start and the in-band reset (B).
    assert len(rec[f"{root}/events/episode"]) == 2
    assert rec[f"{root}/events/episode"].steps[1] == 11 * K  # 10 chunks + the hold chunk, then reset
    assert len(rec[f"{L.session_root('sessB')}/events/episode"]) == 2
    assert rec[f"{root}/outcome"].scalars == [[1.0, pytest.approx(0.93)]]
    assert rec[f"{root}/monitors/jerk_rms"].steps[-1] == a.global_step - 1


def test_joint_groups_bound_the_entity_count() -> None:
    assert L.joint_groups(14) == [[i] for i in range(14)]
    groups = L.joint_groups(100)
    assert len(groups) <= L.MAX_ACTION_ENTITIES
    assert sorted(j for g in groups for j in g) == list(range(100))
    assert L.group_label([3, 4, 5], [f"j{i}" for i in range(6)]) == "j3..j5"
    assert L.path_part("left arm/waist joint") == "left_arm_waist_joint"


def test_many_joints_are_packed_and_camera_frames_logged(tmp_path: Path) -> None:
    bus = EventBus()
    path = tmp_path / "wide.rrd"
    dim = 70
    contract = Contract.box(lower=-1.0, upper=1.0, max_delta=np.inf, dim=dim, name="wide")
    sink = RerunSink(bus, [f"save {path}"], contract=contract).start()
    guard = SafetyGuard(contract, "clip", executed_steps=K)
    bus.publish("session_start", "wide", {"contract": "wide", "contract_version": 1, "monitor_only": False})
    raw = np.full((H, dim), 0.5)
    raw[0, 69] = 2.0
    enforced, report = guard.step(raw)
    image = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    bus.publish("chunk", "wide", {"chunk": 0, "raw": raw, "enforced": enforced, "report": report.to_dict(),
                                  "proxy_timing": {}, "fault": None, "image": image})
    sink.close()
    rec = read_recording(path)
    assert len(rec["/sessions/wide/camera"]) == 1  # a simulated robot's camera frame
    actions = sorted(e for e in rec if e.startswith("/sessions/wide/actions/"))
    assert len(actions) == len(L.joint_groups(dim)) <= L.MAX_ACTION_ENTITIES
    (last,) = [e for e in actions if e.endswith(("/j69", "..j69"))]
    row = rec[last].values()[0]
    assert row[-4:].tolist() == [2.0, 1.0, -1.0, 1.0]  # joint 69: raw, enforced (clipped), lower, upper


# ---------------------------------------------------------------------------------- CLI / specs


def test_rerun_arguments_parse_several_outputs(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_rerun_arguments(parser)
    args = parser.parse_args(["--rerun", "web", "--rerun", "save", str(tmp_path / "r.rrd"), "--rerun", "connect",
                              "--rerun-queue", "64"])
    assert [str(s) for s in args.rerun] == ["web", f"save {tmp_path / 'r.rrd'}", "connect rerun+http://127.0.0.1:9876/proxy"]
    assert args.rerun_queue == 64
    assert start_sink_from_args(parser.parse_args([]), EventBus()) is None
    for bad in (["--rerun", "save"], ["--rerun", "save", "x.txt"], ["--rerun", "bogus"], ["--rerun", "web", "x"],
                ["--rerun", "connect", "http://host:1/"]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_start_sink_from_args_records_and_closes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    add_rerun_arguments(parser)
    path = tmp_path / "cli.rrd"
    bus = EventBus()
    sink = start_sink_from_args(parser.parse_args(["--rerun", "save", str(path)]), bus, app_id="test-cli")
    assert sink is not None
    guard = demo_guard(2)
    pub = RelayLike(bus, "cli", guard, bounds_in_start=True)
    pub.start()
    pub.chunk()
    sink.close()
    sink.close()  # idempotent
    assert "Rerun recording:" in capsys.readouterr().err
    assert len(read_recording(path)["/sessions/cli/actions/waist"]) == K
    assert bus.subscriptions == ()  # close() unsubscribed


def test_viewer_commands_bind_loopback() -> None:
    web = web_viewer_command(9091, "rerun+http://127.0.0.1:9877/proxy")
    assert web[web.index("--bind") + 1] == "127.0.0.1" and web[-1] == "rerun+http://127.0.0.1:9877/proxy"
    spawn = spawn_viewer_command(9999, "1GiB")
    assert spawn[spawn.index("--bind") + 1] == "127.0.0.1" and spawn[spawn.index("--port") + 1] == "9999"
    assert web_viewer_url(1, "rerun+http://127.0.0.1:2/proxy") == "http://127.0.0.1:1/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A2%2Fproxy"


# ---------------------------------------------------------------------------------- never blocks


def _dead_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed on exit: nothing listens there


def _chunk_payload(i: int) -> dict:
    enforced = np.zeros((H, D))
    return {"chunk": i, "raw": enforced, "enforced": enforced, "fault": None, "proxy_timing": {},
            "report": {"chunk": i, "step_start": i * K, "executed_steps": K, "monitors": {"m": 0.0},
                       "p_values": [0.5] * K, "detector": {"statistic": 0.0, "threshold": 5.0}}}


def _publish_burst(bus: EventBus, n: int) -> np.ndarray:
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        bus.publish("chunk", "burst", _chunk_payload(i))
        times[i] = time.perf_counter() - t0
    return times


@pytest.mark.parametrize("isolation", ["process", "thread"])
def test_slow_viewer_never_slows_publishing(tmp_path: Path, isolation: str) -> None:
    """A worker stalled 50 ms per event (test hook) with a 16-event queue: publish stays fast and
    the queue drops (and counts) the oldest events instead of growing or blocking."""
    bus = EventBus()
    sink = RerunSink(bus, [OutputSpec("save", str(tmp_path / "slow.rrd"))], queue_size=16, worker_delay_s=0.05,
                     isolation=isolation).start()
    try:
        bus.publish("session_start", "burst", {"contract": None, "monitor_only": True})
        baseline = _publish_burst(EventBus(), 2000)  # same payloads, no subscriber
        times = _publish_burst(bus, 2000)
        assert times.sum() < 1.0  # 2000 events; a blocking sink would need >= 2000 * 50 ms
        assert np.median(times) < max(20 * np.median(baseline), 50e-6)
        assert sink.queued <= 16
        assert sink.dropped >= 2000 - 16 - 40  # the worker took at most a few events meanwhile
        t0 = time.monotonic()
    finally:
        sink.close(timeout_s=2.0)
    assert time.monotonic() - t0 < 6.0  # bounded close although the worker is slow
    s = sink.stats()
    assert s["enqueued"] == 2001
    assert s["enqueued"] == s["taken"] + (s["dropped"] - sink.discarded_on_close) + s["queued"]


def test_unreachable_viewer_never_blocks(tmp_path: Path) -> None:
    """connect to a port nobody listens on: start returns, publishing at a high rate stays fast,
    the recording file output still works, and overflow is dropped and counted."""
    bus = EventBus()
    path = tmp_path / "dead.rrd"
    t0 = time.monotonic()
    sink = RerunSink(bus, [f"connect rerun+http://127.0.0.1:{_dead_port()}/proxy", f"save {path}"],
                     queue_size=32).start()
    assert time.monotonic() - t0 < 15.0
    try:
        bus.publish("session_start", "burst", {"contract": None, "monitor_only": True})
        times = _publish_burst(bus, 5000)
        assert times.sum() < 2.0
        assert np.percentile(times, 99) < 5e-3
        assert sink.dropped > 0
        t0 = time.monotonic()
    finally:
        sink.close()
    assert time.monotonic() - t0 < 12.0  # drain <= 3 s, flush <= 2 s, the SDK's ~5 s last connect attempt
    logged = read_recording(path)["/sessions/burst/actions/j0"]
    assert 0 < len(logged) <= 5000 * K and len(logged) % K == 0


# ---------------------------------------------------------------------------------- what the robot sees


def test_robot_observation_frames_state_and_the_session_panel(tmp_path: Path) -> None:
    """The proxy's camera hook puts the robot's observation bytes on chunk events; the sink decodes
    them (off the relay) into camera frames and a state plot, and keeps one panel per session:
    contract, alarm state, and a live monitor ranking once a source has 5 successes and 5 failures."""
    from safecontract.wire.msgpack_numpy import packb

    bus = EventBus()
    path = tmp_path / "robot.rrd"
    contract = Contract.box(lower=-1.0, upper=1.0, max_delta=0.5, dim=D, name="box", joint_names=JOINTS)
    guard = SafetyGuard(contract, "clip", executed_steps=K)
    sink = RerunSink(bus, [f"save {path}"], contract=contract, joint_names=JOINTS,
                     contract_resolver=lambda name, version: contract if name == contract.name else None).start()
    green = np.zeros((48, 64, 3), np.uint8)
    green[..., 1] = 200
    for i in range(12):  # 12 episodes of one source: the even ones succeed and have a low 'sig' monitor
        sid = f"ep{i:02d}"
        guard.reset()
        bus.publish("session_start", sid, {"contract": contract.name, "contract_version": 1, "mode": "clip",
                                           "exec_steps": K, "path": "/src", "monitor_only": False})
        for c in range(2):
            raw = np.full((H, D), 0.01 * c)
            enforced, report = guard.step(raw)
            d = report.to_dict()
            d["monitors"] = {**d["monitors"], "sig": float(i % 2) + 0.01 * i}
            payload = {"chunk": report.chunk, "raw": raw, "enforced": enforced, "report": d, "proxy_timing": {},
                       "fault": None}
            if c == 0:  # the observation bytes exactly as a robot sends them (HWC and LeRobot CHW frames)
                payload["observation"] = {"codec": "msgpack-numpy", "bytes": packb({
                    "observation.state": np.arange(D, dtype=np.float64) + i, "observation.images.top": green,
                    "observation.image": green.transpose(2, 0, 1).copy()})}
            bus.publish("chunk", sid, payload)
        if i == 0:
            bus.publish("alarm", sid, {"chunk": 1, "source": "detector", "message": "change detector alarm",
                                       "detector": {"statistic": 9.0, "threshold": 5.0, "n_alarms": 1}})
        bus.publish("outcome", sid, {"success": i % 2 == 0, "steps": 2 * K, "coverage": 0.5, "episode": 0})
        bus.publish("session_end", sid, {"reason": "robot disconnected", "chunks": 2, "holds": 0, "violations": 0,
                                         "alarms": int(i == 0), "faulted": False, "duration_s": 1.0})
    sink.close()
    assert sink.stats()["errors"] == 0
    rec = read_recording(path)
    root = L.session_root("ep00")
    for key in ("observation.images.top", "observation.image"):
        frames = rec[f"{root}/camera/{key}"]
        assert frames.steps == [0] and frames.images[0][0] == "image/jpeg" and frames.images[0][1] > 0
    state = rec[f"{root}/state"]
    assert state.steps == [0] and state.values()[0].tolist() == [0.0, 1.0, 2.0]
    # The panel is logged once per sink batch with the session's latest state.
    first = rec[f"{root}/panel"].texts[-1]
    assert "source `/src`" in first and "**Contract:** `box` v1 · mode `clip`" in first
    assert "hard tier (enforced): waist ∈ [-1, 1]" in first and "velocity ≤ 0.5/step" in first
    assert "**Alarm state: ALARM** (1 alarm" in first and "1 succeeded, 0 failed" in first
    assert "**Recommended monitors" in first  # "not ranked yet" or the live ranking: batching decides
    last = rec[f"{L.session_root('ep11')}/panel"].texts[-1]
    # 6 ok / 6 failed by then: the live ranking names 'sig' (higher in every failed episode) first.
    assert "Recommended monitors** (live, this source's 6 ok / 6 failed episodes)" in last
    assert "best AUROC: sig 1.00" in last
    assert "quiet, no alarm" in last


def test_panel_states_the_alarm_guarantee_and_stored_recommendations() -> None:
    from safecontract.dashboard.panel import SessionPanel, contract_summary, markdown

    contract = demo_guard(4).contract.to_dict()
    contract["metadata"] = {**contract.get("metadata", {}), "recommended_monitors": {"/src": ["stall_rate"]}}
    summary = contract_summary(contract)
    assert len(repr(summary)) < 2000  # the alarm's calibration arrays stay behind
    text = markdown(SessionPanel("s1", source="/src", contract="c", version=3, mode="clip", contract_dict=summary),
                    None)
    alarm = contract["alarm"]
    assert f"alarm `{alarm['kind']}`" in text and f"from {alarm['n_episodes']} held-out demo episodes" in text
    assert "**Recommended monitors** (stored with the contract): stall_rate" in text
    assert "quiet, no alarm" in text
    monitor_only = markdown(SessionPanel("s2"), None)
    assert "monitor-only" in monitor_only
    from safecontract.dashboard import panel
    from safecontract.proxy.selection import ranking as select

    assert panel.MIN_PER_CLASS == select.MIN_PER_CLASS
