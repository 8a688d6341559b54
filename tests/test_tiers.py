"""Two-tier contracts (schema v2): hard tier enforced, soft tier only monitored, v1 upgrade, holds that never jump."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safecontract.proxy.contract.calibrate import calibrate
from safecontract.proxy.contract.model import (
    SCHEMA_VERSION,
    AlarmCalibration,
    Contract,
    ContractUpgradeWarning,
    SoftTier,
)
from safecontract.proxy.enforcement.enforcer import Enforcer
from safecontract.proxy.enforcement.modes import get_mode, mode_names
from safecontract.proxy.guard import NoSafeActionError, SafetyGuard

PROPS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def two_tier(state_key: str | None = "observation.state") -> Contract:
    """Hard box [0, 10]^2, |Δ| <= 2; a tighter soft tier inside it."""
    soft = SoftTier(lower=[3.0, 3.0], upper=[7.0, 7.0], max_delta=[0.5, 0.5], max_accel=[0.2, 0.2], alpha=0.05)
    return Contract.box(0.0, 10.0, 2.0, dim=2, soft=soft, state_key=state_key, name="two-tier")


def smooth_episodes(n: int, length: int = 80, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [5.0 + rng.normal(0, 0.5, 2) + np.cumsum(rng.normal(0, 0.05, (length, 2)), axis=0) for _ in range(n)]


# ---------------------------------------------------------------------------------------- dispatch
def test_mode_table_covers_exactly_the_modes_and_unknown_modes_raise() -> None:
    assert all(get_mode(name).name == name for name in mode_names())  # every name has its mode class
    for bad in ("teleport", "", "CLIP"):
        with pytest.raises(ValueError, match="unknown enforcement mode"):
            Enforcer(two_tier(), bad)
        with pytest.raises(ValueError):
            SafetyGuard(two_tier(), bad)


# ---------------------------------------------------------------------------------------- properties
chunks = st.lists(
    st.tuples(st.integers(1, 6), st.integers(0, 2**31 - 1), st.sampled_from(["walk", "spike", "far", "nan"])),
    min_size=1, max_size=6)


def _chunk(h: int, seed: int, kind: str, start: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = start + np.cumsum(rng.normal(0, 1.5, (h, 2)), axis=0)
    if kind == "spike":
        c[rng.integers(h), rng.integers(2)] += rng.choice([-1, 1]) * 40.0
    elif kind == "far":
        c += 100.0
    elif kind == "nan":
        c[rng.integers(h), rng.integers(2)] = np.nan
    return c


@PROPS
@given(stream=chunks, mode=st.sampled_from(["clip", "scale", "reject"]),
       s0=st.tuples(st.floats(-50, 60), st.floats(-50, 60)))
def test_no_enforced_action_leaves_its_hard_bounds(stream, mode: str, s0) -> None:
    c = two_tier()
    guard = SafetyGuard(c, mode, executed_steps=3)
    state = np.array(s0)
    prev = None
    for h, seed, kind in stream:
        out, _ = guard.step(_chunk(h, seed, kind, np.clip(state, 0, 10)), current_state=state)
        assert np.isfinite(out).all() and (out >= c.lower).all() and (out <= c.upper).all()
        k = min(3, out.shape[0])
        seq = out[:k] if prev is None else np.vstack([prev, out[:k]])
        assert (np.abs(np.diff(seq, axis=0)) <= c.max_delta).all()
        prev = out[k - 1:k]


@PROPS
@given(stream=chunks, mode=st.sampled_from(list(mode_names())))
def test_soft_tier_never_changes_an_action(stream, mode: str) -> None:
    with_soft = two_tier()
    hard_only = Contract.box(0.0, 10.0, 2.0, dim=2, state_key="observation.state")
    a, b = SafetyGuard(with_soft, mode), SafetyGuard(hard_only, mode)
    state = np.array([5.0, 5.0])
    for h, seed, kind in stream:
        chunk = _chunk(h, seed, kind, state)
        out_a, rep_a = a.step(chunk, current_state=state)
        out_b, rep_b = b.step(chunk, current_state=state)
        np.testing.assert_array_equal(out_a, out_b)
        assert (rep_a.held, rep_a.modified_steps, rep_a.violation_counts) == (rep_b.held, rep_b.modified_steps,
                                                                              rep_b.violation_counts)


def test_soft_exceedances_are_reported_as_signals_only() -> None:
    guard = SafetyGuard(two_tier(), "clip")
    chunk = np.array([[5.0, 5.0], [5.4, 5.0], [7.3, 5.0], [8.0, 5.0]])  # soft box, velocity and accel broken
    out, rep = guard.step(chunk)
    np.testing.assert_array_equal(out, chunk)  # inside the hard tier: untouched
    assert rep.modified_steps == 0 and rep.violations == []
    assert rep.soft_exceedances == {"bounds": 2, "velocity": 2, "acceleration": 2}
    assert rep.to_dict()["soft_exceedances"] == rep.soft_exceedances


# ---------------------------------------------------------------------------------------- holds
def test_first_chunk_fault_holds_at_the_robots_position_or_raises() -> None:
    c = two_tier()
    guard = SafetyGuard(c, "clip")
    assert guard.state_key == "observation.state"
    nan = np.full((4, 2), np.nan)
    with pytest.raises(NoSafeActionError):
        guard.step(nan)  # no executed action, no robot position: never a made-up pose
    assert guard.next_chunk == 0 and guard.last_action is None and guard.summary()["chunks"] == 0
    out, rep = guard.step(nan, current_state=np.array([12.0, 4.0]))  # outside the hard box: clipped
    assert rep.held and rep.chunk == 0
    np.testing.assert_array_equal(out, [[10.0, 4.0]] * 4)
    assert not np.allclose(out[0], c.midpoint)
    # The hold is now the executed action: the next chunk is velocity-limited from there.
    out, _ = guard.step(np.array([[4.0, 4.0]]), current_state=np.array([0.0, 0.0]))
    np.testing.assert_allclose(out, [[8.0, 4.0]], atol=1e-12)  # 10 - max_delta (a few ulps inside)


@pytest.mark.parametrize("mode", mode_names())
def test_first_chunk_rules_in_every_mode(mode: str) -> None:
    bad_shape = np.zeros((3, 5))
    with pytest.raises(NoSafeActionError):
        SafetyGuard(two_tier(), mode).step(bad_shape)
    out, rep = SafetyGuard(two_tier(), mode).step(bad_shape, current_state=[1.0, 2.0])
    assert rep.held and out.shape == (3, 2) and (out == [1.0, 2.0]).all()  # the chunk's own horizon
    # An unusable robot position is no position.
    with pytest.raises(NoSafeActionError):
        SafetyGuard(two_tier(), mode).step(bad_shape, current_state=[np.nan, 2.0])
    with pytest.raises(NoSafeActionError):
        SafetyGuard(two_tier(), mode).step(bad_shape, current_state=[1.0, 2.0, 3.0])


def test_reject_on_the_first_chunk_holds_at_the_state_not_at_the_rejected_action() -> None:
    guard = SafetyGuard(two_tier(), "reject")
    with pytest.raises(NoSafeActionError):
        guard.step(np.array([[50.0, 5.0], [5.0, 5.0]]))
    out, rep = guard.step(np.array([[50.0, 5.0], [5.0, 5.0]]), current_state=[2.0, 2.0])
    assert rep.held and (out == [2.0, 2.0]).all()


def test_watchdog_hold_before_and_after_the_first_action() -> None:
    guard = SafetyGuard(two_tier(), "clip", executed_steps=2)
    with pytest.raises(NoSafeActionError):
        guard.hold(4, "timeout")
    hold, rep = guard.hold(4, "timeout", current_state=np.array([1.0, 9.0]))
    assert rep.held and rep.chunk == 0 and (hold == [1.0, 9.0]).all()
    out, _ = guard.step(np.array([[2.0, 9.0], [3.0, 9.0], [9.0, 9.0]]))
    hold, _ = guard.hold(None, "timeout", current_state=np.array([7.0, 7.0]))  # executed action known: it wins
    np.testing.assert_array_equal(hold, np.tile(out[1], (3, 1)))


# ---------------------------------------------------------------------------------------- schema v2
def test_v2_round_trip_keeps_tiers_state_key_and_alarm() -> None:
    c, _ = calibrate(smooth_episodes(25), envelope=(np.zeros(2), np.full(2, 10.0)), state_key="observation.state")
    d = json.loads(json.dumps(c.to_dict(), allow_nan=False))
    assert d["schema_version"] == SCHEMA_VERSION == 2 and d["state_key"] == "observation.state"
    assert set(d["soft"]) == {"lower", "upper", "max_delta", "max_accel", "alpha", "conformal"}
    assert set(d["alarm"]) == {"kind", "threshold", "beta", "n_episodes", "holdout_rate", "guarantee", "params"}
    back = Contract.from_dict(d)
    assert back == c and back.alarm == c.alarm and back.beta == 0.05
    assert (c.soft.lower >= c.lower).all() and (c.soft.upper <= c.upper).all()
    assert (c.soft.max_delta <= c.max_delta).all()
    ep = smooth_episodes(1, seed=9)[0]
    ga, gb = SafetyGuard(c, "clip"), SafetyGuard(back, "clip")
    for i in range(0, 80, 7):
        assert ga.step(ep[i:i + 7])[1].detector == gb.step(ep[i:i + 7])[1].detector


def v1_document() -> dict:
    return {"schema_version": 1, "name": "old", "dim": 2, "joint_names": None, "lower": [0.0, 1.0], "upper": [4.0, 5.0],
            "max_delta": [0.5, None], "max_accel": None, "max_jerk": None,
            "metadata": {"conformal": {"kind": "linf_zscore", "mu": [2.0, 3.0], "sigma": [1.0, 1.0], "n_cal": 3,
                                       "scores": [0.5, 1.0, 2.0], "ranks": None},
                         "calibration": {"alpha": 0.1}, "source": "test"}}


def test_a_v1_document_loads_with_a_notice_and_unchanged_behaviour(tmp_path) -> None:
    with pytest.warns(ContractUpgradeWarning, match="recalibrate|Recalibrate"):
        c = Contract.from_dict(v1_document())
    np.testing.assert_array_equal(c.lower, [0.0, 1.0])
    np.testing.assert_array_equal(c.soft.lower, c.lower)
    np.testing.assert_array_equal(c.soft.max_delta, c.max_delta)
    assert math.isinf(c.soft.max_delta[1]) and c.soft.alpha == 0.1 and c.soft.scorer.n_cal == 3
    assert c.alarm is None and c.state_key is None and "conformal" not in c.metadata
    assert "schema v1" in c.metadata["schema_notice"] and c.metadata["source"] == "test"
    assert SafetyGuard(c, "clip").step(np.array([[2.0, 3.0]]))[1].detector["kind"] == "bernoulli_llr_cusum"
    path = tmp_path / "old.json"
    path.write_text(json.dumps(v1_document()))
    with pytest.warns(ContractUpgradeWarning):
        loaded = Contract.load(path)
    assert loaded == c and Contract.from_dict(loaded.to_dict()) == c  # v2 from then on, no second notice
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Contract.from_dict(loaded.to_dict())


@pytest.mark.parametrize(
    "mutate, msg",
    [
        (lambda d: d.update(schema_version=3), "schema_version"),
        (lambda d: d.update(schema_version=True), "schema_version"),
        (lambda d: d.update(state_key=""), "state_key"),
        (lambda d: d.update(state_key=5), "state_key"),
        (lambda d: d["soft"].update(bogus=1), "unknown contract soft keys"),
        (lambda d: d["soft"].update(lower=[-1.0, 3.0]), "inside the hard tier"),
        (lambda d: d["soft"].update(max_delta=[0.5, 9.0]), "inside the hard tier"),
        (lambda d: d["soft"].update(alpha=1.5), "alpha"),
        (lambda d: d["soft"].pop("upper"), "missing required key 'upper'"),
        (lambda d: d.update(alarm={"kind": "magic", "beta": 0.05}), "unknown alarm kind"),
        (lambda d: d.update(alarm={"kind": "episode_cusum", "beta": 0.0}), "beta"),
        (lambda d: d.update(alarm={"kind": "episode_cusum", "beta": 0.05, "threshold": -1}), "threshold"),
        (lambda d: d.update(alarm={"kind": "episode_cusum", "beta": 0.05, "extra": 1}), "unknown contract alarm keys"),
        (lambda d: d.update(soft=[1, 2]), "soft"),
        (lambda d: d.update(alarm={"kind": "episode_cusum", "beta": 0.05}), "alarm.params are malformed"),
    ],
)
def test_strict_validation_of_v2_documents(mutate, msg: str) -> None:
    d = two_tier().to_dict()
    mutate(d)
    with pytest.raises(ValueError, match=msg):
        Contract.from_dict(d)


def test_v1_with_unknown_keys_is_rejected() -> None:
    d = v1_document()
    d["soft"] = None  # a v2 key in a v1 document: someone mixed schemas
    with pytest.raises(ValueError, match="schema_version 1"):
        Contract.from_dict(d)


def test_alarm_calibration_reports_its_minimum_episode_count() -> None:
    assert AlarmCalibration(beta=0.05).min_episodes == 19
    assert AlarmCalibration(beta=0.1).min_episodes == 9


def test_calibrate_cli_takes_beta_and_state_key_and_prints_both_tiers(tmp_path, capsys) -> None:
    from safecontract.cli import main
    from safecontract.formats import save_episodes_npz

    demos = save_episodes_npz(tmp_path / "demos.npz", smooth_episodes(12))
    out = tmp_path / "c.json"
    assert main(["calibrate", str(demos), "--out", str(out), "--beta", "0.1", "--state-key", "observation.state"]) == 0
    text = capsys.readouterr().out
    assert "hard tier (enforced)" in text and "soft tier (monitored" in text and "guarantee" in text
    c = Contract.load(out)
    assert c.state_key == "observation.state" and c.alarm.beta == 0.1 and c.alarm.n_episodes == 12
