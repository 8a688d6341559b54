"""SafetyGuard: the composition of contract, enforcement, monitors and change detection per session."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safecontract.proxy import Contract, MonitorConfig, SafetyGuard, episode_metrics
from safecontract.proxy.guard import NoSafeActionError, calibrate_contract


def demo_episodes(n: int = 30, length: int = 200, dim: int = 3, seed: int = 0) -> list[np.ndarray]:
    """Smooth, exchangeable demonstration episodes (random walks in velocity), env units."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        vel = np.cumsum(rng.normal(0, 0.01, size=(length, dim)), axis=0)
        eps.append(np.cumsum(vel, axis=0) * 0.1 + rng.normal(0, 1.0, size=dim))
    return eps


@pytest.fixture(scope="module")
def demos() -> list[np.ndarray]:
    return demo_episodes()


@pytest.fixture(scope="module")
def guard_contract(demos):
    contract, report = calibrate_contract(demos, alpha=0.05, seed=0, name="synthetic")
    return contract, report


def strictly_json(obj) -> str:
    return json.dumps(obj, allow_nan=False)


def test_compliant_chunk_passes_unchanged_and_report_is_wire_safe(guard_contract):
    contract, _ = guard_contract
    guard = SafetyGuard(contract, "clip")
    mid = (contract.lower + contract.upper) / 2
    chunk = mid + np.zeros((10, contract.dim))
    enforced, report = guard.step(chunk)
    np.testing.assert_array_equal(enforced, chunk)
    assert report.violations == [] and not report.held and report.modified_steps == 0
    d = report.to_dict()
    text = strictly_json(d)  # no NaN, no ndarray, no numpy scalars
    assert "ndarray" not in text
    assert d["n_steps"] == 10 and d["executed_steps"] == 10 and len(d["p_values"]) == 10
    assert set(d["monitors"]) >= {"reversal_rate", "jerk_mean", "stall_rate"}


def test_out_of_bounds_spike_is_clipped_and_recorded_with_its_global_step(guard_contract):
    contract, _ = guard_contract
    guard = SafetyGuard(contract, "clip")
    mid = (contract.lower + contract.upper) / 2
    guard.step(np.tile(mid, (10, 1)))  # steps 0..9
    chunk = np.tile(mid, (10, 1))
    chunk[4, 1] = contract.upper[1] + 100.0
    enforced, report = guard.step(chunk)  # steps 10..19
    assert np.all(enforced <= contract.upper) and np.all(enforced >= contract.lower)
    deltas = np.abs(np.diff(np.vstack([mid, enforced]), axis=0))
    assert np.all(deltas <= contract.max_delta + 1e-12)
    bounds = [v for v in report.violations if v.kind == "bounds"]
    assert len(bounds) == 1 and bounds[0].step == 14 and bounds[0].chunk == 1 and bounds[0].joint == 1
    assert report.violation_counts["bounds"] == 1 and report.modified_steps >= 1


@pytest.mark.parametrize(
    "bad",
    [
        np.full((10, 3), np.nan),
        np.array([[0.0, np.inf, 0.0]] * 10),
        np.zeros((10, 4)),  # wrong D
        np.zeros(3),  # wrong rank
        np.array([["a", "b", "c"]] * 10),  # not numeric
        [[0.0, 1.0], [0.0]],  # ragged
    ],
    ids=["nan", "inf", "wrong-dim", "1-d", "strings", "ragged"],
)
def test_invalid_chunks_never_pass_in_any_mode(guard_contract, bad):
    contract, _ = guard_contract
    for mode in ("monitor", "clip", "scale", "reject"):
        guard = SafetyGuard(contract, mode)
        mid = (contract.lower + contract.upper) / 2
        first, _ = guard.step(np.tile(mid, (10, 1)))
        enforced, report = guard.step(bad)
        assert report.held, mode
        assert enforced.ndim == 2 and enforced.shape[1] == contract.dim and np.isfinite(enforced).all()
        np.testing.assert_array_equal(enforced, np.tile(first[-1], (enforced.shape[0], 1)))
        assert report.violations and report.violations[0].kind in ("non_finite", "shape", "dtype")
        strictly_json(report.to_dict())


def test_executed_steps_sets_the_carried_action_and_the_monitored_prefix(guard_contract):
    contract, _ = guard_contract
    k = 4
    guard = SafetyGuard(contract, "clip", executed_steps=k)
    rng = np.random.default_rng(1)
    mid = (contract.lower + contract.upper) / 2
    raw_executed = []
    for _ in range(6):
        chunk = mid + np.cumsum(rng.normal(0, 0.2 * contract.max_delta, size=(10, contract.dim)), axis=0)
        enforced, report = guard.step(chunk)
        assert report.executed_steps == k and len(report.p_values) == k
        raw_executed.append(chunk[:k])
        np.testing.assert_array_equal(guard.last_action, enforced[k - 1])
    offline = episode_metrics(np.vstack(raw_executed), guard._monitor_config)
    streamed = guard.episode_metrics()
    for name, value in offline.items():
        assert streamed[name] == pytest.approx(value, rel=1e-9, abs=1e-12), name
    assert guard.summary()["steps"] == 6 * k


def iid_episodes(n: int, length: int, dim: int, seed: int) -> list[np.ndarray]:
    """Exchangeable frames (i.i.d. around a fixed pose): the setting the computed ARL assumes."""
    rng = np.random.default_rng(seed)
    return [rng.normal(0.0, 1.0, size=(length, dim)) for _ in range(n)]


def test_detector_is_quiet_on_exchangeable_data_and_alarms_on_a_sustained_shift():
    contract, _ = calibrate_contract(iid_episodes(20, 200, 3, seed=5), alpha=0.05, seed=0)
    guard = SafetyGuard(contract, "monitor")
    alarms_in = 0
    for ep in iid_episodes(3, 200, 3, seed=6):
        guard.reset()
        for start in range(0, 200, 10):
            alarms_in += guard.step(ep[start:start + 10])[1].alarm
    # ARL0 >= 10,000 steps by construction: 600 null steps alarm with probability ~6 %; this seed doesn't.
    assert alarms_in == 0
    guard.reset()
    shifted = np.tile(contract.upper + 0.5 * (contract.upper - contract.lower), (10, 1))
    fired_at = None
    for i in range(30):
        _, report = guard.step(shifted)
        assert all(p < 0.05 for p in report.p_values)
        if report.alarm:
            fired_at = i
            break
    assert fired_at is not None, "a stream of out-of-distribution actions must raise an alarm"
    assert report.detector["n_alarms"] >= 1 and report.detector["statistic"] is not None


def test_correlated_demo_like_episodes_can_alarm_which_is_why_false_alarms_are_measured(demos, guard_contract):
    # Frames within an episode are not exchangeable: an episode that sits in the tail of the
    # demo distribution yields a run of p < alpha, and the CUSUM (whose ARL assumes i.i.d.
    # exceedances) alarms. This documents the limit; experiments report the measured false-alarm
    # rate on successful episodes instead of trusting the i.i.d. ARL.
    contract, _ = guard_contract
    guard = SafetyGuard(contract, "monitor")
    exceed = []
    for ep in demo_episodes(n=3, length=200, seed=99):
        guard.reset()
        for start in range(0, 200, 10):
            exceed += [p < 0.05 for p in guard.step(ep[start:start + 10])[1].p_values]
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, np.array(exceed, int), 0]))).max()
    assert runs > 10  # long runs of exceedances: not Bernoulli(alpha)


def test_reset_starts_a_new_episode(guard_contract):
    contract, _ = guard_contract
    guard = SafetyGuard(contract, "clip")
    mid = (contract.lower + contract.upper) / 2
    guard.step(np.tile(mid, (10, 1)))
    far = np.tile(contract.upper, (10, 1))
    guard.reset()
    enforced, report = guard.step(far)  # no predecessor after reset: no velocity clamp from `mid`
    np.testing.assert_array_equal(enforced, far)
    assert report.chunk == 0 and report.step_start == 0 and guard.summary()["chunks"] == 1


def test_watchdog_hold_repeats_the_last_executed_action(guard_contract):
    contract, _ = guard_contract
    guard = SafetyGuard(contract, "clip", executed_steps=5)
    mid = (contract.lower + contract.upper) / 2
    chunk = mid + np.linspace(0, 1, 10)[:, None] * 0.5 * contract.max_delta
    enforced, _ = guard.step(chunk)
    hold, report = guard.hold(reason="timeout", fault={"kind": "timeout"})
    assert hold.shape == (10, contract.dim)
    np.testing.assert_array_equal(hold, np.tile(enforced[4], (10, 1)))
    assert report.held and report.hold_reason == "timeout" and report.to_dict()["fault"] == {"kind": "timeout"}


def test_monitor_only_guard_passes_actions_but_never_invents_a_pose():
    guard = SafetyGuard(None, "monitor")
    chunk = np.arange(20.0).reshape(10, 2)
    out, report = guard.step(chunk)
    np.testing.assert_array_equal(out, chunk)
    assert report.contract == "none" and report.violations == []
    nan = np.full((10, 2), np.nan)
    out, report = guard.step(nan)
    assert report.held and np.isfinite(out).all()
    np.testing.assert_array_equal(out, np.tile(chunk[-1], (10, 1)))
    fresh = SafetyGuard(None, "monitor")
    with pytest.raises(NoSafeActionError):
        fresh.step(nan)
    with pytest.raises(NoSafeActionError):
        SafetyGuard(None, "monitor").hold(10)
    with pytest.raises(ValueError):
        SafetyGuard(None, "clip")


def test_a_stored_contract_rebuilds_the_same_guard(guard_contract):
    contract, _ = guard_contract
    restored = Contract.from_dict(json.loads(json.dumps(contract.to_dict())))
    a, b = SafetyGuard(contract, "clip"), SafetyGuard(restored, "clip")
    rng = np.random.default_rng(3)
    mid = (contract.lower + contract.upper) / 2
    for _ in range(5):
        chunk = mid + rng.normal(0, 2.0, size=(10, contract.dim))
        ea, ra = a.step(chunk)
        eb, rb = b.step(chunk)
        np.testing.assert_array_equal(ea, eb)
        assert ra.p_values == rb.p_values and ra.monitors == rb.monitors
    assert MonitorConfig.from_dict(restored.metadata["monitors"]) == a._monitor_config


def test_from_demos_reports_calibration(demos):
    guard = SafetyGuard.from_demos(demos, alpha=0.1, mode="scale", seed=2)
    assert guard.mode == "scale" and guard.calibration_report is not None
    assert guard.calibration_report.alpha == 0.1
    with pytest.raises(ValueError):
        SafetyGuard.from_demos(demos, mode="teleport")


def test_deferred_observation_gives_the_same_monitoring_and_reports_alarms_one_chunk_late():
    contract, _ = calibrate_contract(iid_episodes(20, 200, 3, seed=5), alpha=0.05, seed=0)
    shifted = np.tile(contract.upper + 0.5 * (contract.upper - contract.lower), (10, 1))
    normal = iid_episodes(1, 40, 3, seed=8)[0]
    stream = [normal[:10], normal[10:20]] + [shifted] * 12 + [normal[20:30]]

    sync = SafetyGuard(contract, "clip")
    sync_out = [sync.step(c) for c in stream]
    sync_reports = [r for _, r in sync_out]

    deferred = SafetyGuard(contract, "clip")
    sent, observed = [], []
    for c, (sync_enforced, _) in zip(stream, sync_out, strict=True):
        enforced, report = deferred.enforce_chunk(c)
        sent.append(report.to_dict())  # what goes to the robot, before observation
        assert report.p_values == [] and report.observed_through_chunk == report.chunk - 1
        observed.append(deferred.observe(report))
        # the proxy's events: the dict sent, completed with what observe filled in, is the full report
        assert {**sent[-1], **report.observed_dict()} == report.to_dict()
        np.testing.assert_array_equal(enforced, sync_enforced)  # the same enforcement, not delayed
    for a, b in zip(sync_reports, observed, strict=True):
        assert a.monitors == b.monitors and a.p_values == b.p_values and a.alarm == b.alarm
        assert a.violation_counts == b.violation_counts and a.held == b.held
    assert deferred.summary()["alarms"] == sync.summary()["alarms"] >= 1
    fired = [i for i, r in enumerate(observed) if r.alarm]
    # Every alarm reaches the robot exactly once, in the response to the chunk after it fired.
    assert [i for i, d in enumerate(sent) if d["alarm"]] == [i + 1 for i in fired if i + 1 < len(stream)]
    assert deferred.episode_metrics() == sync.episode_metrics()


def test_skipping_observe_never_loses_a_chunk():
    contract, _ = calibrate_contract(iid_episodes(10, 100, 2, seed=1), alpha=0.05, seed=0)
    chunks = iid_episodes(1, 50, 2, seed=2)[0].reshape(5, 10, 2)
    a, b = SafetyGuard(contract, "clip"), SafetyGuard(contract, "clip")
    for c in chunks:
        a.step(c)
        b.enforce_chunk(c)  # observe() never called: the next call (or summary) catches up
    assert a.episode_metrics() == b.episode_metrics()
    assert a.summary() == b.summary()


def test_calibration_measures_the_detectors_false_alarms_on_holdout_demos(guard_contract, demos):
    from safecontract.proxy.guard import holdout_false_alarms

    contract, report = guard_contract
    dh = report.detector_holdout
    assert dh is not None and dh["episodes"] == report.n_holdout_episodes == len(report.holdout_episodes)
    again = holdout_false_alarms(contract, [demos[i] for i in report.holdout_episodes])
    assert again == dh and 0 <= dh["alarmed"] <= dh["episodes"] and dh["rate"] == dh["alarmed"] / dh["episodes"]
    assert "holdout demos" in report.format_table()
    # Far-off "episodes" must alarm: the count is a real measurement, not a constant.
    far = [np.tile(contract.upper + 10 * (contract.upper - contract.lower), (60, 1))] * 2
    assert holdout_false_alarms(contract, far) == {"episodes": 2, "alarmed": 2, "rate": 1.0}


def test_chunk_report_fields_keep_the_order_the_guard_builds_them_in():
    # SafetyGuard builds both reports by position (the hot path): a reordered or inserted field must
    # fail here, not mislabel a report.
    from safecontract.proxy.reports import ChunkReport, EnforcementReport, MonitoringReport

    assert list(EnforcementReport._fields) == [
        "chunk", "step_start", "n_steps", "executed_steps", "mode", "contract", "held", "hold_reason",
        "modified_steps", "max_correction", "violations", "violation_counts", "unexecuted_violations", "guard_us",
        "fault", "raw", "state", "received_at", "observation", "samples"]
    assert list(MonitoringReport._fields) == [
        "observed_through_chunk", "monitors", "p_values", "detector", "alarm", "soft_exceedances", "observe_us"]
    assert list(ChunkReport._fields) == ["enforcement", "monitoring"]
    # Every field of both parts reads through the pair by name.
    guard = SafetyGuard(Contract.box(-np.ones(2), np.ones(2), 0.5), "clip", backend="numpy")
    _, report = guard.step(np.zeros((4, 2)))
    for part in (report.enforcement, report.monitoring):
        for name in part._fields:
            if name not in ("raw", "state", "received_at", "observation", "samples"):
                assert getattr(report, name) is getattr(part, name)


def test_report_dicts_are_json_builtins_whatever_the_values() -> None:
    # to_dict's shortcuts (all finite Python floats) must not let NaN, infinities or numpy scalars through.
    from safecontract.proxy.enforcement.violations import ViolationTable
    from safecontract.proxy.reports import ChunkReport, EnforcementReport, MonitoringReport

    def report(monitors, p_values, magnitude):
        table = ViolationTable.of(10, 2, np.array([0, 1]), np.array([0, 1]), np.array([0, 1]), np.array([1.5, 0.2]),
                                  np.array([1.0, 0.1]), np.array([0.5, magnitude]))
        return ChunkReport(EnforcementReport(2, 10, 5, 5, "clip", "c", False, None, 1, 0.5, table, table.counts()),
                           MonitoringReport(1, monitors, p_values, {"kind": "x"}, False, {}))

    clean = report({"a": 1.0, "b": 2.5}, [0.5, 0.25], 0.1).to_dict()
    assert clean["monitors"] == {"a": 1.0, "b": 2.5} and clean["p_values"] == [0.5, 0.25]
    assert [v["magnitude"] for v in clean["violations"]] == [0.5, 0.1]
    for monitors, p_values, magnitude in (({"a": float("nan"), "b": 1.0}, [0.5, float("inf")], float("inf")),
                                          ({"a": np.float64(1.0), "b": 2.0}, [np.float64(0.5), None], -np.inf),
                                          ({"a": 1e308, "b": 1e308}, [1e308, 1e308], np.nan)):
        d = report(monitors, p_values, magnitude).to_dict()
        strictly_json(d)
        assert all(v is None or type(v) is float for v in (*d["monitors"].values(), *d["p_values"]))
        assert d["violations"][1]["magnitude"] is None and d["violations"][0]["magnitude"] == 0.5
    d = report({"a": float("nan"), "b": 1e308}, [1e308, 1e308], 0.1).to_dict()
    assert d["monitors"] == {"a": None, "b": 1e308} and d["p_values"] == [1e308, 1e308]


def test_step_reports_the_alarm_of_a_chunk_whose_observe_was_skipped():
    # A caller that mixes enforce_chunk (observe skipped) and step: the skipped chunk is observed when the next
    # call comes, and an alarm it raises must reach the caller in step's report, not vanish.
    rng = np.random.default_rng(0)
    demos = [np.cumsum(rng.normal(0, 0.05, (80, 3)), axis=0) for _ in range(30)]

    def run(skip_every_other: bool) -> tuple[int, int]:
        guard = SafetyGuard.from_demos(demos, mode="monitor", executed_steps=4)
        walk, x, reported = np.random.default_rng(5), np.zeros(3), 0
        for c in range(60):
            chunk = x + np.cumsum(walk.normal(0, 0.05 if c < 10 else 0.6, (8, 3)), axis=0)
            enforced, report = guard.enforce_chunk(chunk) if skip_every_other and c % 2 == 0 else guard.step(chunk)
            reported += int(report.monitoring.alarm)
            x = enforced[3]
        return guard.summary()["alarms"], reported

    raised, reported = run(skip_every_other=True)
    assert raised >= 4 and reported == raised
    assert run(skip_every_other=False) == (raised, raised)
