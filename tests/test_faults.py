"""Synthetic fault profiles: each produces the signature it claims on a smooth base, deterministically."""

from __future__ import annotations

import time

import numpy as np
import pytest

from safecontract.sim_server.policies import make_policy
from safecontract.sim_server.policies.base import PolicyDisconnect, SinePolicy
from safecontract.sim_server.policies.faults import (
    FAULTS,
    FaultedPolicy,
    FaultSpec,
    format_fault_specs,
    parse_fault_specs,
)

H, D = 16, 3


def _base() -> SinePolicy:
    # Smooth: |delta| <= 2 pi * 100 / 60 ~ 10.5 px per step; range [156, 356] on every joint.
    return SinePolicy(action_dim=D, horizon=H, period=60.0, amplitude=100.0, center=256.0)


def _run(policy, n_chunks: int, seed: int = 0) -> np.ndarray:
    policy.reset(seed)
    return np.concatenate([policy.infer({}) for _ in range(n_chunks)])


def _faulted(spec: str, **kw) -> FaultedPolicy:
    return FaultedPolicy(_base(), spec, **kw)


def _jerk(traj: np.ndarray) -> float:
    return float(np.mean(np.abs(np.diff(traj, n=3, axis=0))))


def _near_zero_fraction(traj: np.ndarray, tol: float = 0.05) -> float:
    return float(np.mean(np.all(np.abs(np.diff(traj, axis=0)) < tol, axis=1)))


def test_quantize_snaps_to_grid_and_raises_jerk() -> None:
    base = _run(_base(), 40)
    q = _run(_faulted("quantize"), 40)
    step = 0.125 * 200.0  # step_rel x (action_high - action_low)
    assert np.allclose((q - 156.0) / step, np.round((q - 156.0) / step))
    assert len(np.unique(q)) <= 9  # a small codebook: 200 / 25 + 1 levels
    assert _jerk(q) > 20 * _jerk(base)
    q_abs = _run(_faulted("quantize:step=10"), 10)
    assert np.allclose((q_abs - 156.0) / 10.0, np.round((q_abs - 156.0) / 10.0))


def test_lag_is_smooth_but_sluggish() -> None:
    base = _run(_base(), 40)
    lag = _run(_faulted("lag:alpha=0.1"), 40)
    assert _jerk(lag) <= _jerk(base)                 # still smooth
    assert np.ptp(lag[100:], axis=0).min() < 0.8 * np.ptp(base[100:], axis=0).min()  # attenuated
    assert np.abs(lag - base).mean() > 20.0          # lags behind the command


def test_lag_carries_state_from_the_last_executed_step() -> None:
    k = 5
    policy = _faulted("lag:alpha=0.2", executed_steps=k)
    base = _base()
    policy.reset(0)
    base.reset(0)
    first = policy.infer({})
    base.infer({})
    x_next = base.infer({})
    second = policy.infer({})
    want = first[k - 1] + 0.2 * (x_next[0] - first[k - 1])
    assert np.allclose(second[0], want)


def test_stall_raises_fraction_of_near_zero_deltas() -> None:
    base = _run(_base(), 60)
    stalled = _run(_faulted("stall:p=0.05,steps=20"), 60)
    assert _near_zero_fraction(base) == 0.0
    assert _near_zero_fraction(stalled) > 0.2
    assert np.abs(np.diff(stalled, axis=0)).max() <= np.abs(np.diff(base, axis=0)).max() + 1e-9  # no jumps


def test_chunk_replays_stale_chunks_with_boundary_jumps() -> None:
    base = _run(_base(), 30)
    stale = _run(_faulted("chunk:every=3"), 30)
    chunks = stale.reshape(30, H, D)
    assert np.array_equal(chunks[1], chunks[0]) and np.array_equal(chunks[2], chunks[0])
    assert np.array_equal(chunks[3], base.reshape(30, H, D)[3])
    deltas = np.abs(np.diff(stale, axis=0)).max(axis=1)
    boundary = deltas[H - 1 :: H]
    within = np.delete(deltas, np.arange(H - 1, len(deltas), H))
    assert np.median(boundary) > 5 * np.median(within)


def test_noise_has_the_configured_sigma() -> None:
    base = _run(_base(), 100)
    noisy = _run(_faulted("noise:sigma=25"), 100)
    resid = noisy - base
    assert abs(resid.std() - 25.0) < 1.0       # 4800 samples: se of the std ~ 0.26
    assert abs(resid.mean()) < 1.5
    rel = _run(_faulted("noise"), 100) - base  # default 3% of the 200 px range = 6 px
    assert abs(rel.std() - 6.0) < 0.3


def test_spike_rare_large_jumps_at_rate_p() -> None:
    base = _run(_base(), 200)
    spiky = _run(_faulted("spike:p=0.02,mag=80"), 200)
    diff = np.abs(spiky - base)
    hit = diff > 1e-9
    assert np.allclose(diff[hit], 80.0)
    assert np.all(hit.sum(axis=1) <= 1)          # one joint per spike
    n = len(base)
    rate = hit.any(axis=1).mean()
    assert abs(rate - 0.02) < 4.5 * np.sqrt(0.02 * 0.98 / n)
    assert np.abs(np.diff(spiky, axis=0)).max() > 60  # the large jump itself


@pytest.mark.parametrize("value", ["nan", "inf", "mix"])
def test_nan_bursts_at_the_configured_rate(value: str) -> None:
    p, length, n_chunks = 0.02, 3, 200
    policy = _faulted(f"nan:p={p},length={length},value={value}")
    traj = _run(policy, n_chunks)
    fault = policy.faults[0]
    bad_rows = ~np.all(np.isfinite(traj), axis=1)
    # Bernoulli trials are the steps outside a burst; the estimate must match p.
    p_hat = fault.burst_starts / fault.eligible_steps
    assert abs(p_hat - p) < 4.5 * np.sqrt(p * (1 - p) / fault.eligible_steps)
    assert bad_rows.sum() == pytest.approx(fault.burst_starts * length, abs=length)
    assert np.all(np.sum(~np.isfinite(traj), axis=1) <= 1)  # joints=one
    if value == "nan":
        assert np.isnan(traj[bad_rows]).any() and not np.isinf(traj).any()
    elif value == "inf":
        assert not np.isnan(traj).any() and np.isinf(traj).any()
    all_joints = _run(_faulted("nan:p=0.05:joints=all"), 50)
    rows = ~np.isfinite(all_joints)
    assert np.all(rows.all(axis=1) == rows.any(axis=1))


def test_slow_adds_latency() -> None:
    policy = _faulted("slow:ms=40")
    policy.reset(0)
    t0 = time.perf_counter()
    for _ in range(3):
        policy.infer({})
    per_chunk_ms = (time.perf_counter() - t0) / 3 * 1000
    assert per_chunk_ms >= 40.0
    base = _base()
    t0 = time.perf_counter()
    for _ in range(3):
        base.infer({})
    assert (time.perf_counter() - t0) / 3 * 1000 < 5.0


def test_drop_raises_after_n_chunks_and_restarts_count() -> None:
    policy = _faulted("drop:after=4")
    policy.reset(0)
    for _ in range(4):
        policy.infer({})
    with pytest.raises(PolicyDisconnect) as info:
        policy.infer({})
    assert not info.value.abort
    for _ in range(4):
        policy.infer({})
    with pytest.raises(PolicyDisconnect):
        policy.infer({})
    abort = _faulted("drop:after=0,mode=abort")
    with pytest.raises(PolicyDisconnect) as info:
        abort.infer({})
    assert info.value.abort


@pytest.mark.parametrize("spec", ["quantize+stall", "noise", "spike:p=0.05", "nan:p=0.05:value=mix",
                                  "stall+noise+chunk", "lag+spike"])
def test_seeding_is_deterministic(spec: str) -> None:
    a = _run(_faulted(spec), 20, seed=7)
    b = _run(_faulted(spec), 20, seed=7)
    assert np.array_equal(a, b, equal_nan=True)
    policy = _faulted(spec)
    again = _run(policy, 20, seed=7)
    _run(policy, 5, seed=99)
    assert np.array_equal(_run(policy, 20, seed=7), again, equal_nan=True)  # reset fully reseeds
    if any(name in spec for name in ("noise", "spike", "stall", "nan")):
        assert not np.array_equal(_run(_faulted(spec), 20, seed=8), a, equal_nan=True)


def test_spec_grammar() -> None:
    assert parse_fault_specs("noise:sigma=25,stall") == [FaultSpec("noise", {"sigma": "25"}), FaultSpec("stall", {})]
    assert parse_fault_specs("spike:p=0.1,mag=5+stall:steps=3:p=0.2") == [
        FaultSpec("spike", {"p": "0.1", "mag": "5"}), FaultSpec("stall", {"steps": "3", "p": "0.2"})]
    assert parse_fault_specs(["quantize", "lag"]) == [FaultSpec("quantize"), FaultSpec("lag")]
    assert parse_fault_specs(None) == [] and parse_fault_specs("") == []
    assert format_fault_specs(parse_fault_specs("noise:sigma=25+stall")) == "noise:sigma=25+stall"
    for bad, match in [("bogus", "unknown fault"), ("sigma=3", "before any fault"),
                       ("noise:sigmx=1", "no parameter"), ("noise:sigma=abc", "must be a float"),
                       ("stall:steps=2.5", "must be a int"), ("nan:value=zero", "must be one of"),
                       ("stall:p=2", "p must be"), ("lag:alpha=0", "alpha must be"), ("noise:sigma", "KEY=VALUE"),
                       ("drop:after=-1", "after must be")]:
        with pytest.raises(ValueError, match=match):
            parse_fault_specs(bad)
    assert set(FAULTS) == {"quantize", "lag", "stall", "chunk", "noise", "spike", "nan", "slow", "drop"}


def test_make_policy_inline_and_list_faults_and_metadata() -> None:
    inline = make_policy("sine+quantize+stall", seed=3, horizon=H, action_dim=D)
    listed = make_policy("sine", faults="quantize,stall", seed=3, horizon=H, action_dim=D)
    assert inline.metadata["policy"] == listed.metadata["policy"] == "sine+quantize+stall"
    assert inline.metadata["base_policy"] == "sine"
    assert [f["name"] for f in inline.metadata["faults"]] == ["quantize", "stall"]
    assert "synthetic" in inline.metadata["synthetic_faults"]
    assert np.array_equal(_run(inline, 10, seed=3), _run(listed, 10, seed=3))


def test_faults_keep_dtype_and_shape() -> None:
    policy = FaultedPolicy(SinePolicy(action_dim=D, horizon=H, dtype="float32"), "noise+spike")
    out = policy.infer({})
    assert out.shape == (H, D) and out.dtype == np.float32


def test_scale_fallback_without_metadata_range() -> None:
    class NoRange(SinePolicy):
        def __init__(self) -> None:
            super().__init__(action_dim=D, horizon=H)
            self.metadata = {k: v for k, v in self.metadata.items() if k not in ("action_low", "action_high")}

    base = NoRange()
    base.reset(0)
    ptp = np.ptp(base.infer({}), axis=0)
    policy = FaultedPolicy(NoRange(), "quantize")
    policy.infer({})
    assert np.allclose(policy._ctx.scale, ptp)


@pytest.mark.parametrize("filt", ["lag", "stall"])
def test_filters_are_not_poisoned_by_non_finite_input(filt: str) -> None:
    # nan first (same seed stream as nan alone, fault index 0): the filter sees NaN rows and must
    # give finite output wherever its input is finite (lag passes NaN rows through, stall holds).
    nan_spec = "nan:p=0.2:joints=all"
    inputs = _run(_faulted(nan_spec), 30)
    traj = _run(_faulted(f"{nan_spec},{filt}"), 30)
    assert not np.isfinite(inputs).all()
    finite_in = np.isfinite(inputs).all(axis=1)
    assert np.isfinite(traj[finite_in]).all()
    if filt == "stall":
        assert np.isfinite(traj).all()


def test_make_policy_options_and_errors(tmp_path) -> None:
    # `horizon` reaches constructors named action_horizon (the PushT expert).
    assert make_policy("pusht-expert", horizon=4).metadata["action_horizon"] == 4
    # `task` is context: dropped for task-agnostic policies; other unknown options are refused.
    assert make_policy("sine", task="pusht").metadata["policy"] == "sine"
    with pytest.raises(ValueError, match="does not take option 'bogus'"):
        make_policy("sine", bogus=1)
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("no-such-policy")
    with pytest.raises(ValueError, match="not available"):
        make_policy("safecontract.sim_server.policies.no_such_module:Policy")
    with pytest.raises(ValueError, match="did not build a ChunkPolicy"):
        make_policy("collections:OrderedDict")
    own = make_policy("safecontract.sim_server.policies.base:HoldPolicy", action_dim=2, horizon=3, value=1.0)
    assert np.array_equal(own.infer({}), np.ones((3, 2)))
    # The longest existing-path prefix is the base, so a folder named with '+' still parses.
    from safecontract.sim_server.policies import split_policy_spec

    folder = tmp_path / "ckpt+v2"
    folder.mkdir()
    assert split_policy_spec(f"{folder}+noise:sigma=2+stall") == (str(folder), "noise:sigma=2+stall")
    assert split_policy_spec("sine+lag") == ("sine", "lag")


def test_scripted_test_policies_and_helpers() -> None:
    from safecontract.sim_server.policies.base import HoldPolicy, PolicyInputError, as_chunk, make_metadata

    sine = SinePolicy(action_dim=2, horizon=30, period=30.0, amplitude=[1.0, 2.0], center=0.0)
    sine.reset(4)
    a = sine.infer({})
    assert np.allclose(a[0], sine.infer({})[0])  # stride = H = one full period
    assert np.allclose(np.abs(a).max(axis=0), [1.0, 2.0], atol=0.02)
    sine.reset(4)
    assert np.array_equal(sine.infer({}), a)
    hold = HoldPolicy(action_dim=2, horizon=3, track_state=True)
    assert np.array_equal(hold.infer({"observation.state": np.array([1.0, 2.0])}), [[1.0, 2.0]] * 3)
    with pytest.raises(PolicyInputError, match="shape"):
        hold.infer({"observation.state": np.zeros(3)})
    with pytest.raises(PolicyInputError, match="lacks"):
        hold.infer({})
    with pytest.raises(ValueError, match="dtype"):
        as_chunk(np.zeros((3, 2), np.int64), 3, 2)
    with pytest.raises(ValueError, match="shape"):
        as_chunk(np.zeros((2, 3)), 3, 2)
    with pytest.raises(ValueError, match="action_low"):
        make_metadata("x", 2, 3, action_low=[0.0])
    meta = make_metadata("x", 2, 3, ["k"], action_low=np.zeros(2), extra=np.float32(1.5))
    assert meta["action_low"] == [0.0, 0.0] and type(meta["extra"]) is float
