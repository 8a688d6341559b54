"""The episode-calibrated alarm: its false-alarm rate per EPISODE, its power on faults, exact replay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safecontract.proxy.alarm.episode_alarm import (
    EpisodeAlarm,
    EvidenceModel,
    calibrate_threshold,
    episode_maximum,
    statistic_path,
)
from safecontract.proxy.contract.calibrate import calibrate
from safecontract.proxy.guard import DetectorConfig, SafetyGuard, calibrate_contract


def nominal(n: int, seed: int, length: int = 120) -> list[np.ndarray]:
    """Exchangeable episodes whose frames are strongly dependent: each has its own offset (a "tail"
    episode sits far from the mean for its whole length) and smooth, episode-specific motion."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        t = np.arange(length)[:, None]
        freq, phase = rng.uniform(0.02, 0.06, 2), rng.uniform(0, 2 * np.pi, 2)
        path = 20 * np.sin(freq * t + phase) + rng.normal(0, 8.0, 2)
        eps.append(100.0 + path + np.cumsum(rng.normal(0, 0.05, (length, 2)), axis=0))
    return eps


ENVELOPE = (np.zeros(2), np.full(2, 200.0))


def _fresh_rate(contract, episodes) -> float:
    model = EvidenceModel.from_params(contract.alarm.params, contract.soft.scorer, hard=contract)
    return float(np.mean([episode_maximum(model, e) > contract.alarm.threshold for e in episodes]))


def test_episode_calibrated_false_alarm_rate_is_at_most_beta_on_fresh_nominal_episodes() -> None:
    beta, n_demo, n_fresh, reps = 0.1, 40, 100, 8
    rates, frame_rates, llr_rates = [], [], []
    for r in range(reps):
        contract, report = calibrate(nominal(n_demo, seed=100 + r), beta=beta, envelope=ENVELOPE, seed=r)
        assert report.alarm["enough"] and report.alarm["n_episodes"] == n_demo
        fresh = nominal(n_fresh, seed=1000 + r)
        rates.append(_fresh_rate(contract, fresh))
        # The same statistic with a PER-FRAME threshold (the (1-β) quantile of S_t over the held-out
        # frames rather than of the episode maxima) must break the bound: this test can fail.
        model = EvidenceModel.from_params(contract.alarm.params, contract.soft.scorer, hard=contract)
        paths = np.concatenate([statistic_path(model, ep) for ep in nominal(n_demo, seed=100 + r)])
        frame_thr = float(np.quantile(paths, 1 - beta))
        frame_rates.append(float(np.mean([episode_maximum(model, e) > frame_thr for e in fresh])))
        # ... and so does the per-frame computed-ARL detector (ARL0 = 10,000 steps, i.i.d. frames assumed).
        guard = SafetyGuard(contract, "monitor", detector=DetectorConfig(kind="bernoulli_llr_cusum"))
        fired = []
        for ep in fresh:
            guard.reset()
            fired.append(any(guard.step(ep[i:i + 10])[1].alarm for i in range(0, len(ep), 10)))
        llr_rates.append(float(np.mean(fired)))
    # Conditional on a calibration set the rate is Beta(n+1-k, k) (mean 4/41 = 0.098, sd 0.046);
    # over 8 calibrations the mean has sd ~0.017 plus the fresh-episode binomial noise (~0.01).
    slack = 3 * math.sqrt(0.046**2 / reps + beta * (1 - beta) / (reps * n_fresh))
    print(f"episode-calibrated {np.mean(rates):.3f}, per-frame threshold {np.mean(frame_rates):.3f}, "
          f"computed-ARL detector {np.mean(llr_rates):.3f}, slack {slack:.3f}")
    assert np.mean(rates) <= beta + slack, rates
    assert np.mean(frame_rates) > beta + slack, frame_rates
    assert np.mean(llr_rates) > beta + slack, llr_rates


def test_the_alarm_catches_sustained_faults() -> None:
    contract, _ = calibrate(nominal(40, seed=7), beta=0.05, envelope=ENVELOPE)
    rng = np.random.default_rng(8)
    base = nominal(30, seed=9)
    noisy = [e + rng.normal(0, 1.5, e.shape) for e in base]
    frozen = []
    for e in base:
        f = e.copy()
        f[30:70] = f[30]  # a 40-step freeze
        frozen.append(f)
    spiked = []
    for e in base:
        s = e.copy()
        s[50, 0] += 150.0  # one far-out action, beyond the hard tier
        spiked.append(s)
    assert _fresh_rate(contract, base) <= 0.1
    for name, eps in (("noise", noisy), ("freeze", frozen), ("spike", spiked)):
        assert _fresh_rate(contract, eps) >= 0.7, name


def test_streaming_is_chunking_invariant_and_equals_the_guard() -> None:
    contract, _ = calibrate_contract(nominal(30, seed=3), envelope=ENVELOPE)
    model = EvidenceModel.from_params(contract.alarm.params, contract.soft.scorer, hard=contract)
    ep = nominal(1, seed=4)[0].copy()
    ep[60:90] = ep[60]  # a freeze, so the statistic actually rises
    whole = EpisodeAlarm(model, contract.alarm.threshold)
    whole.update(ep)
    assert statistic_path(model, ep).max() == episode_maximum(model, ep)
    rng = np.random.default_rng(5)
    cuts = np.sort(rng.choice(np.arange(1, len(ep)), 14, replace=False))
    pieces = EpisodeAlarm(model, contract.alarm.threshold)
    guard = SafetyGuard(contract, "clip")
    guard_fired = []
    parts = np.split(ep, cuts)
    for part in parts:
        pieces.update(part)
        guard_fired.append(guard.step(part)[1].alarm)
    assert pieces.maximum == whole.maximum and pieces.alarm_steps == whole.alarm_steps and whole.n_alarms >= 1
    # The guard flags each chunk in which an alarm step lies (a chunk may hold more than one).
    starts = np.concatenate([[0], cuts])
    expected = [any(a <= t < a + len(p) for t in whole.alarm_steps) for a, p in zip(starts, parts, strict=True)]
    assert guard_fired == expected and guard.summary()["alarms"] == sum(expected)
    state = guard.summary()["detector"]
    assert state["kind"] == "episode_cusum" and state["n_alarms"] == whole.n_alarms
    assert state["statistics"]["episode_cusum"]["maximum"] == whole.maximum
    unreset = EpisodeAlarm(model, None)
    unreset.update(ep)
    assert episode_maximum(model, ep) == unreset.maximum >= whole.maximum


def test_threshold_is_the_conformal_order_statistic_and_too_few_episodes_are_flagged() -> None:
    m = np.arange(1.0, 21.0)  # 20 maxima
    tc = calibrate_threshold(m, 0.05)
    assert (tc.rank, tc.threshold, tc.enough) == (20, 20.0, True) and tc.guarantee == pytest.approx(1 / 21)
    tc = calibrate_threshold(m[:10], 0.05)  # 10 < 19: no finite threshold has the guarantee
    assert tc.rank == 10 and tc.threshold == 10.0 and not tc.enough and tc.guarantee == pytest.approx(1 / 11)
    assert calibrate_threshold(m, 0.2).rank == math.ceil(21 * 0.8)
    assert calibrate_threshold([], 0.05).threshold is None
    _, report = calibrate(nominal(10, seed=1), envelope=ENVELOPE)
    assert not report.alarm["enough"] and any("guarantee" in w for w in report.warnings)
    assert "TOO FEW EPISODES" in report.format_table()
    _, report = calibrate(nominal(30, seed=1), envelope=ENVELOPE)
    text = report.format_table()
    assert report.alarm["enough"] and "guarantee: P(a new nominal episode alarms) <=" in text
    assert "hard tier" in text and "soft tier" in text and report.touches["hard"]["n_episodes"] == 30


def test_demonstrations_essentially_never_touch_the_hard_tier() -> None:
    contract, report = calibrate(nominal(40, seed=11), envelope=ENVELOPE)
    assert report.touches["hard"]["episodes"] <= 0.05 and report.touches["hard"]["frames"] <= 0.001
    assert report.touches["soft"]["frames"] > report.touches["hard"]["frames"]
    guard = SafetyGuard(contract, "clip")
    modified = steps = 0
    for ep in nominal(40, seed=12):
        guard.reset()
        for i in range(0, len(ep), 8):
            _, rep = guard.step(ep[i:i + 8])
            modified += rep.modified_steps
            steps += rep.n_steps
    assert modified / steps <= 0.005
