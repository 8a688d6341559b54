"""The alarm calibrated on a policy's own rollouts: conformal thresholds over per-episode maxima, the infinite case,
the fallback to all in-distribution rollouts, the empirical guarantee, and traces streamed through a MonitorSet."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from safecontract.proxy.alarm.policy_calibration import (
    EpisodeTrace,
    PolicyCalibration,
    calibrate_policy,
    conformal_threshold,
    first_alarm,
    min_episodes_for,
    monitor_traces,
)
from safecontract.proxy.contract.conformal import conformal_quantile_index
from safecontract.proxy.monitors.base import ChunkView, metric_names, offline_metrics
from safecontract.proxy.monitors.config import MonitorConfig


def _trace(success: bool, peak: float, length: int = 100) -> EpisodeTrace:
    """An episode whose monitor "m" rises to ``peak`` at step 50 (and "n" to twice that)."""
    return EpisodeTrace(success, length, np.array([0, 25, 50]), {"m": [0.0, peak / 2, peak], "n": [0.0, 0.0, 2 * peak]})


def _one(success: bool, peak: float) -> EpisodeTrace:
    return EpisodeTrace(success, 10, np.array([0]), {"m": [peak]})


def test_conformal_quantile_index_and_the_infinite_case() -> None:
    maxima = np.random.default_rng(0).permutation(np.arange(1.0, 21.0))  # 1..20, shuffled
    # n = 20, β = 0.1: k = ceil(21 · 0.9) = ceil(18.9) = 19 → the 19th smallest maximum, 19.
    assert conformal_threshold(maxima, 0.1) == (19.0, 19)
    # β = 0.05: k = ceil(21 · 0.95) = ceil(19.95) = 20 → 20.
    assert conformal_threshold(maxima, 0.05) == (20.0, 20)
    # n = 8, β = 0.1: k = ceil(9 · 0.9) = ceil(8.1) = 9 > 8 → unattainable.
    thr, k = conformal_threshold(maxima[:8], 0.1)
    assert math.isinf(thr) and thr > 0 and k == 9
    # ... and n = 9 is the first finite one: k = ceil(10 · 0.9) = 9 → the largest of the nine.
    assert conformal_threshold(np.arange(1.0, 10.0), 0.1) == (9.0, 9)
    assert min_episodes_for(0.1) == 9
    assert min_episodes_for(0.05) == 19
    assert min_episodes_for(0.2) == 4  # n = 3: ceil(4 · 0.8) = 4 > 3; n = 4: ceil(5 · 0.8) = 4
    assert min_episodes_for(0.5) == 1
    for beta in (0.01, 0.03, 0.07, 0.1, 0.15, 0.25, 0.3, 0.9):
        brute = next(n for n in range(1, 1000) if conformal_quantile_index(n, beta) <= n)
        assert min_episodes_for(beta) == brute, beta
    with pytest.raises(ValueError):
        min_episodes_for(0.0)


def test_calibration_on_successes_uses_their_maxima_only() -> None:
    traces = [_trace(True, float(i)) for i in range(1, 21)] + [_trace(False, 1000.0) for _ in range(10)]
    cal = calibrate_policy(traces, 0.1)
    assert cal.calibrated_on == "successes"
    assert (cal.n_episodes, cal.n_successes, cal.n_rollouts, cal.rank) == (20, 20, 30, 19)
    assert cal.thresholds == {"m": 19.0, "n": 38.0}
    assert cal.finite and cal.guarantee == pytest.approx(2 / 21)
    assert cal.warnings == ()
    # The alarm: first step at which the trace exceeds the threshold, strictly.
    assert cal.alarm(_trace(True, 19.0), "m") is None
    assert cal.alarm(_trace(True, 20.0), "m") == 50
    assert cal.alarm(_trace(True, 40.0), "m") == 25
    # JSON round trip.
    back = PolicyCalibration.from_dict(json.loads(json.dumps(cal.to_dict(), allow_nan=False)))
    assert back.thresholds == cal.thresholds and back.rank == 19 and back.calibrated_on == "successes"


def test_too_few_successes_are_infinite_or_untrusted_and_fall_back_to_all_rollouts() -> None:
    few = [_trace(True, float(i)) for i in range(1, 6)] + [_trace(False, float(100 + i)) for i in range(25)]
    cal = calibrate_policy(few, 0.1)  # fallback "none": stays on the 5 successes
    assert cal.calibrated_on == "successes" and cal.n_episodes == 5
    assert cal.rank == 6 and not cal.finite and cal.min_episodes == 9
    assert all(math.isinf(v) for v in cal.thresholds.values())
    assert any("can never fire" in w and "at least 9" in w for w in cal.warnings)
    assert cal.alarm(_trace(False, 1e9), "m") is None
    d = cal.to_dict()
    assert d["thresholds"] == {"m": None, "n": None}
    json.dumps(d, allow_nan=False)
    assert math.isinf(PolicyCalibration.from_dict(d).thresholds["m"])

    fb = calibrate_policy(few, 0.1, fallback="all")
    assert fb.calibrated_on == "all_in_distribution"
    assert (fb.n_episodes, fb.n_successes, fb.n_rollouts) == (30, 5, 30)
    # n = 30: k = ceil(31 · 0.9) = ceil(27.9) = 28 → the 28th smallest of 1..5, 100..124: 122.
    assert fb.rank == 28 and fb.thresholds["m"] == 122.0
    assert len(fb.warnings) == 1 and "all 30 in-distribution rollouts" in fb.warnings[0]
    assert "only 5 successful" in fb.warnings[0]

    # 12 successes: finite (>= 9) but under the trust floor (20): a warning, no fallback unless asked.
    twelve = [_trace(True, float(i)) for i in range(1, 13)] + [_trace(False, 500.0) for _ in range(20)]
    cal12 = calibrate_policy(twelve, 0.1)
    assert cal12.calibrated_on == "successes" and cal12.finite
    assert cal12.thresholds["m"] == 12.0  # k = ceil(13 · 0.9) = 12
    assert any("too few to trust" in w for w in cal12.warnings)
    assert calibrate_policy(twelve, 0.1, fallback="all").calibrated_on == "all_in_distribution"
    assert calibrate_policy(twelve, 0.1, fallback="all", trust_floor=10).calibrated_on == "successes"


def test_the_guarantee_holds_empirically_on_fresh_exchangeable_successes() -> None:
    rng = np.random.default_rng(1234)
    beta, n, fresh, reps = 0.1, 29, 200, 400  # n = 29: k = 27, bound (n + 1 − k)/(n + 1) = 0.1 exactly
    # Episodes are drawn i.i.d. (with replacement) from a pool of traces: a continuous one (2000 distinct
    # maxima) and one with heavy ties (maxima 0..5, where ties can only lower the false-alarm rate).
    for peaks, tight in ((rng.lognormal(0.0, 1.0, 2000), True), (np.arange(6.0), False)):
        pool = [_one(True, float(x)) for x in peaks]
        rates = []
        for _ in range(reps):
            cal = calibrate_policy([pool[i] for i in rng.integers(0, peaks.size, n)], beta)
            assert cal.rank == 27
            rates.append(float(np.mean(peaks[rng.integers(0, peaks.size, fresh)] > cal.thresholds["m"])))
        # sd of the mean over 400 repetitions ≈ 0.003 (continuous case): 0.012 is 4 sd of slack.
        assert np.mean(rates) <= beta + 0.012
        if tight:  # a continuous score attains β in expectation: a wrong (too high) rank would show
            assert np.mean(rates) >= beta - 0.012


def test_trace_validation_alarm_and_round_trip() -> None:
    t = EpisodeTrace(True, 20, [0, 4, 8, 12], {"m": [1.0, 3.0, 5.0, 2.0]})
    assert first_alarm(t.steps, t.values["m"], 3.0) == 8  # 3.0 does not exceed 3.0
    assert t.alarm("m", 5.0) is None and t.alarm("m", 0.0) == 0
    assert t.running_max("m", 3) == 1.0 and t.running_max("m", 8) == 5.0 and t.running_max("m", -1) is None
    assert EpisodeTrace.from_dict(json.loads(json.dumps(t.to_dict()))).values["m"].tolist() == [1.0, 3.0, 5.0, 2.0]
    with pytest.raises(ValueError):
        EpisodeTrace(True, 20, [0, 8, 4], {"m": [1.0, 2.0, 3.0]})
    with pytest.raises(ValueError):
        EpisodeTrace(True, 5, [0, 8], {"m": [1.0, 2.0]})  # a value known after the episode's end
    with pytest.raises(ValueError):
        EpisodeTrace(True, 20, [0, 4], {"m": [1.0, float("nan")]})
    with pytest.raises(ValueError):
        EpisodeTrace(True, 20, [0, 4], {"m": [1.0]})
    with pytest.raises(ValueError):
        calibrate_policy([EpisodeTrace(True, 0, [], {"m": []})], 0.1)  # no chunks, no maximum


def _episode(seed: int, n_chunks: int = 12, horizon: int = 8, k: int = 4, dim: int = 2,
             fill_steps: bool = True) -> list[ChunkView]:
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0.0, 3.0, size=(n_chunks * horizon, dim)), axis=0) + 200.0
    views = []
    for c in range(n_chunks):
        raw = pos[c * k: c * k + horizon] + rng.normal(0.0, 0.5, size=(horizon, dim))
        views.append(ChunkView(raw[:k], raw, state=rng.normal(size=5), step_start=c * k if fill_steps else 0,
                               chunk_index=c, received_at=0.1 * c))
    return views


def test_monitor_traces_stream_a_real_monitor_set_and_end_at_offline_metrics() -> None:
    views = _episode(7)
    cfg = MonitorConfig.for_task("pusht")
    trace = monitor_traces(views, cfg, 2, success=False)
    assert trace.success is False and trace.length == 12 * 4
    assert trace.steps.tolist() == [4 * c for c in range(12)]
    assert set(trace.monitors) == set(metric_names())
    final = offline_metrics(views, cfg, dim=2)
    for name, v in final.items():
        assert trace.values[name][-1] == pytest.approx(v, rel=1e-9, abs=1e-12), name
    # Every intermediate value is the metric of the episode so far.
    for c in (0, 3, 8):
        partial = offline_metrics(views[: c + 1], cfg, dim=2)
        for name, v in partial.items():
            assert trace.values[name][c] == pytest.approx(v, rel=1e-9, abs=1e-12), (c, name)
    # One family by name; a record without step_start counts the executed steps; an explicit length wins.
    only = monitor_traces(_episode(7, fill_steps=False), cfg, 2, families=("action_stream",), success=True,
                          length=60)
    assert only.steps.tolist() == [4 * c for c in range(12)] and only.length == 60 and only.success is True
    assert set(only.monitors) == set(metric_names(("action_stream",)))
    assert only.values["total_variation"][-1] == pytest.approx(final["total_variation"])
