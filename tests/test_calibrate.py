"""Split-conformal calibration: order statistic, coverage, velocity limits, envelope, p-values, errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from safecontract.proxy.contract.calibrate import (
    MAX_STORED_SCORES,
    CalibrationReport,
    ConformalScorer,
    calibrate,
    conformal_quantile_index,
)
from safecontract.proxy.contract.model import Contract


def iid_episodes(seed: int, n_eps: int = 20, T: int = 60, D: int = 3) -> list[np.ndarray]:
    """Exchangeable data: i.i.d. frames in i.i.d. episodes (the setting of the conformal guarantee)."""
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 0.2, 5.0])[:D]
    return [rng.standard_t(5, (T, D)) * scale + np.arange(D) for _ in range(n_eps)]


def ramps(seed: int, n_eps: int = 60, T: int = 30) -> list[np.ndarray]:
    """Smooth episodes (steps ~0.01) at very different offsets: shuffling or crossing episode
    boundaries would produce deltas ~100x larger."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n_eps):
        start = rng.uniform(-10, 10, 2)
        steps = rng.uniform(0.0, 0.01, (T, 2)) * rng.choice([-1, 1], 2)
        eps.append(start + np.cumsum(steps, axis=0))
    return eps


def test_quantile_index_is_the_finite_sample_order_statistic() -> None:
    assert conformal_quantile_index(19, 0.05) == 19  # (19+1)·0.95 = 19 despite binary rounding
    assert conformal_quantile_index(18, 0.05) == 19  # > n: infinite quantile
    assert conformal_quantile_index(100, 0.1) == 91
    assert conformal_quantile_index(99, 0.1) == 90
    with pytest.raises(ValueError):
        conformal_quantile_index(10, 0.0)


def test_calibration_follows_the_documented_split_and_order_statistic() -> None:
    eps = iid_episodes(3, n_eps=11)
    contract, rep = calibrate(eps, alpha=0.1, seed=7)
    order = np.random.default_rng(7).permutation(11)
    n_cal = 9  # round(0.8 · 11)
    n_fit = 5  # 0.5 · 9 rounded half up
    fit = np.concatenate([eps[i] for i in order[:n_fit]])
    rank = np.concatenate([eps[i] for i in order[n_fit:n_cal]])
    mu, sigma = fit.mean(0), fit.std(0)
    scores = np.sort((np.abs(rank - mu) / sigma).max(1))
    k = math.ceil((len(scores) + 1) * 0.9)
    assert rep.q_rank == k and rep.q_hat == scores[k - 1]
    # The conformal box is the SOFT tier (monitored); the hard tier is the envelope / extreme rule.
    np.testing.assert_allclose(contract.soft.lower, mu - scores[k - 1] * sigma)
    np.testing.assert_allclose(contract.soft.upper, mu + scores[k - 1] * sigma)
    assert (rep.n_cal_episodes, rep.n_fit_episodes, rep.n_rank_episodes, rep.n_holdout_episodes) == (9, 5, 4, 2)
    assert rep.n_rank_frames == len(rank) and rep.n_fit_frames == len(fit) and rep.n_frames == 11 * 60
    # velocity: within-episode deltas of all calibration episodes
    d = np.concatenate([np.abs(np.diff(eps[i], axis=0)) for i in order[:n_cal]])
    np.testing.assert_allclose(contract.soft.max_delta, np.percentile(d, 99, axis=0))
    # holdout numbers are what they claim to be
    hold = np.concatenate([eps[i] for i in order[n_cal:]])
    inside = (hold >= contract.soft.lower) & (hold <= contract.soft.upper)
    assert rep.coverage_all == inside.all(1).mean()
    np.testing.assert_allclose(rep.coverage_per_joint, inside.mean(0))
    hd = np.concatenate([np.abs(np.diff(eps[i], axis=0)) for i in order[n_cal:]]) <= contract.soft.max_delta
    assert rep.velocity_coverage_all == hd.all(1).mean()
    np.testing.assert_allclose(rep.width_ratio_vs_4sigma, [scores[k - 1] / 4.0] * 3)
    # determinism in the seed, and the seed matters
    c2, _ = calibrate(eps, alpha=0.1, seed=7)
    c3, _ = calibrate(eps, alpha=0.1, seed=8)
    assert c2 == contract and c3 != contract


def test_holdout_coverage_is_at_least_one_minus_alpha_on_exchangeable_data() -> None:
    alpha = 0.1
    covs = []
    for seed in range(16):
        _, rep = calibrate(iid_episodes(seed, n_eps=20, T=60), alpha=alpha, seed=seed)
        covs.append(rep.coverage_all)
    # n_rank = 8 episodes · 60 = 480 frames, holdout 240: per-seed sd ≈ sqrt(.09/480 + .09/240) ≈ 0.024,
    # mean of 16 seeds: sd ≈ 0.006. Expected coverage k/(n+1) = 433/481 ≈ 0.900.
    mean = float(np.mean(covs))
    assert mean >= 1 - alpha - 3 * 0.006, covs
    assert mean <= 1 - alpha + 0.002 + 3 * 0.006, covs  # and not trivially conservative


def test_velocity_limits_come_from_within_episode_deltas() -> None:
    eps = ramps(0)
    contract, rep = calibrate(eps, seed=0)
    assert (contract.soft.max_delta <= 0.01).all()
    frames = np.concatenate(eps)
    shuffled = np.percentile(np.abs(np.diff(np.random.default_rng(0).permutation(frames), axis=0)), 99, axis=0)
    across = np.percentile(np.abs(np.diff(frames, axis=0)), 99, axis=0)  # crossing episode boundaries
    assert (shuffled > 100 * contract.soft.max_delta).all()  # the paper's bug would be ~2 orders too loose
    assert (across > 10 * contract.soft.max_delta).all()
    assert rep.velocity_coverage_all is not None and rep.velocity_coverage_all > 0.95


def test_envelope_is_never_exceeded_and_clipped_joints_are_reported() -> None:
    eps = iid_episodes(1)
    free, _ = calibrate(eps)
    env_lo = np.array([free.soft.lower[0] + 0.5, -1e9, -np.inf])
    env_hi = np.array([np.inf, free.soft.upper[1] - 0.05, 1e9])
    contract, rep = calibrate(eps, envelope=(env_lo, env_hi))
    soft, free_soft = contract.soft, free.soft
    assert (soft.lower >= env_lo).all() and (soft.upper <= env_hi).all()
    assert (contract.lower >= env_lo).all() and (contract.upper <= env_hi).all()  # the hard tier too
    assert rep.envelope_clipped_joints == [0, 1]
    assert soft.lower[0] == env_lo[0] and soft.upper[1] == env_hi[1]
    assert soft.lower[2] == free_soft.lower[2]
    assert "envelope" in rep.format_table()
    with pytest.raises(ValueError, match="entirely outside the envelope"):
        calibrate(eps, envelope=(np.full(3, 1e3), np.full(3, 2e3)))
    with pytest.raises(ValueError, match="envelope vectors must have shape"):
        calibrate(eps, envelope=(np.zeros(2), np.ones(2)))
    with pytest.raises(ValueError, match="lower <= upper"):
        calibrate(eps, envelope=(np.ones(3), np.zeros(3)))


def test_infinite_quantile_falls_back_to_envelope_or_raises() -> None:
    eps = [np.random.default_rng(i).normal(size=(3, 2)) for i in range(5)]  # 2 rank episodes: 6 frames
    with pytest.raises(ValueError, match="too few ranking frames"):
        calibrate(eps, alpha=0.05)
    env = (np.full(2, -4.0), np.full(2, 4.0))
    contract, rep = calibrate(eps, alpha=0.05, envelope=env)
    assert rep.q_hat is None and rep.q_rank > rep.n_rank_frames
    np.testing.assert_array_equal(contract.lower, env[0])
    np.testing.assert_array_equal(contract.upper, env[1])
    assert rep.envelope_clipped_joints == [0, 1] and rep.warnings
    json.dumps(rep.to_dict(), allow_nan=False)
    with pytest.raises(ValueError, match="too few ranking frames"):
        calibrate(eps, alpha=0.05, envelope=(np.full(2, -np.inf), np.full(2, 4.0)))


def test_constant_joint_gets_a_sigma_floor() -> None:
    eps = iid_episodes(2, D=3)
    for e in eps:
        e[:, 1] = 0.5  # a joint that never moves
    contract, rep = calibrate(eps)
    assert rep.constant_joints == [1] and any("never move" in w for w in rep.warnings)
    assert contract.lower[1] <= 0.5 <= contract.upper[1]
    assert contract.upper[1] - contract.lower[1] < 1e-4  # pinned
    assert contract.max_delta[1] > 0 and np.isfinite(rep.q_hat)


@pytest.mark.parametrize(
    "episodes, msg",
    [
        ([], "no episodes"),
        (np.zeros((3, 10, 2)), "list of \\(T_i, D\\) arrays"),
        ([np.zeros(5)] * 4, "must be 2-D"),
        ([np.zeros((5, 2))] * 3 + [np.zeros((5, 3))], "episode 3 has D=3"),
        ([np.zeros((5, 2))] * 3 + [np.zeros((0, 2))], "episode 3 is empty"),
        ([np.zeros((5, 2))] * 2 + [np.array([[0.0, np.nan]] * 5)], "episode 2 contains NaN/Inf"),
        ([np.zeros((5, 2), dtype=bool)] * 4, "real numbers"),
        ([np.zeros((5, 2))] * 2, "at least 3 episodes"),
        ([[[0.0, 1.0], [0.0]]] * 3, "not a rectangular array"),
    ],
)
def test_bad_inputs_raise_clear_errors(episodes, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        calibrate(episodes)


@pytest.mark.parametrize("kw", [dict(alpha=0.0), dict(alpha=1.0), dict(cal_fraction=0.0),
                                dict(cal_fraction=1.5), dict(velocity_percentile=0.0), dict(fit_fraction=1.0)])
def test_bad_parameters(kw: dict) -> None:
    with pytest.raises(ValueError):
        calibrate(iid_episodes(0), **kw)


def test_no_holdout_and_single_frame_episodes() -> None:
    eps = iid_episodes(0, n_eps=10)
    _, rep = calibrate(eps, cal_fraction=1.0)
    assert rep.n_holdout_episodes == 0 and rep.coverage_all is None and rep.velocity_coverage_all is None
    assert "n/a" in rep.format_table()
    one = [np.zeros((1, 2)) + i for i in range(40)]
    with pytest.raises(ValueError, match="at least 2 frames"):
        calibrate(one, alpha=0.5)


def test_report_and_contract_serialise() -> None:
    contract, rep = calibrate(iid_episodes(4), joint_names=["x", "y", "z"], name="demo")
    d = rep.to_dict()
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert CalibrationReport.from_dict(d) == rep
    with pytest.raises(ValueError, match="unknown"):
        CalibrationReport.from_dict({**d, "bogus": 1})
    table = rep.format_table()
    for token in ("x", "y", "z", f"{rep.q_hat:.4f}", "holdout"):
        assert token in table
    back = Contract.from_json(contract.to_json())
    assert back == contract and back.joint_names == ("x", "y", "z") and back.name == "demo"
    scorer = ConformalScorer.from_dict(back.to_dict()["soft"]["conformal"])  # the scorer lives in the soft tier
    probe = np.random.default_rng(0).normal(size=(50, 3))
    orig = ConformalScorer(scorer.mu, scorer.sigma, scorer.cal_scores)
    np.testing.assert_array_equal(scorer.p_values(probe), orig.p_values(probe))
    assert back.metadata["calibration"]["q_hat"] == rep.q_hat


# ---------------------------------------------------------------------------------------- p-values
def test_p_values_with_ties() -> None:
    s = ConformalScorer(np.zeros(1), np.ones(1), np.full(100, 2.0))
    np.testing.assert_array_equal(s.p_values_from_scores(np.array([2.0, 1.0, 2.5])), [1.0, 1.0, 1 / 101])
    s = ConformalScorer(np.zeros(1), np.ones(1), np.array([1.0, 2.0, 2.0, 3.0]))
    # p = (1 + #{s_i >= s}) / (n + 1)
    np.testing.assert_allclose(s.p_values_from_scores(np.array([0.5, 1.0, 2.0, 2.5, 3.0, 9.0])),
                               np.array([5, 5, 4, 2, 2, 1]) / 5)
    np.testing.assert_allclose(s.p_values(np.array([[-2.0], [np.nan]])), [4 / 5, 1 / 5])  # |z|; NaN = worst


def test_p_values_are_super_uniform_under_the_null_even_with_ties() -> None:
    rng = np.random.default_rng(0)
    reps, n = 4000, 10
    values = np.array([0.0, 1.0, 2.0, 3.0])
    probs = np.array([0.4, 0.3, 0.2, 0.1])  # heavily tied, quantised scores
    cal = np.sort(rng.choice(values, (reps, n), p=probs), axis=1)
    test = rng.choice(values, reps, p=probs)
    ge = (cal >= test[:, None]).sum(1)
    gt = (cal > test[:, None]).sum(1)
    p = np.array([ConformalScorer(np.zeros(1), np.ones(1), cal[i]).p_values_from_scores(test[i:i + 1])[0]
                  for i in range(200)])
    np.testing.assert_allclose(p, (1 + ge[:200]) / (n + 1))  # the scorer computes the >= formula
    p_ge = (1 + ge) / (n + 1)
    p_gt = (1 + gt) / (n + 1)  # the paper's strict '>' version
    se = math.sqrt(0.25 / reps)
    for u in (0.05, 0.1, 0.2, 0.5):
        assert (p_ge <= u).mean() <= u + 3 * se
    # strict '>' is badly anti-conservative here: P(p <= 0.1) ≈ 0.18 (every test score at the top tie)
    assert (p_gt <= 0.1).mean() > 0.1 + 5 * se


def test_large_calibration_sets_store_quantiles_conservatively() -> None:
    rng = np.random.default_rng(1)
    full = ConformalScorer(np.zeros(2), np.ones(2), rng.exponential(size=20000))
    d = full.to_dict()
    assert len(d["scores"]) <= MAX_STORED_SCORES and d["n_cal"] == 20000 and d["ranks"][-1] == 20000
    small = ConformalScorer.from_dict(json.loads(json.dumps(d)))
    probe = np.concatenate([rng.exponential(size=2000), full.cal_scores[::97], [0.0, 1e9]])
    exact = full.p_values_from_scores(probe)
    approx = small.p_values_from_scores(probe)
    assert (approx >= exact).all()  # conservative: still valid
    assert (approx - exact).max() <= 20000 / (MAX_STORED_SCORES - 1) / 20001 + 1e-12  # resolution ~1/4096
    assert small.quantile(0.05) >= full.quantile(0.05)
    tiny = ConformalScorer(np.zeros(1), np.ones(1), [0.5, 0.1])
    assert tiny.to_dict()["ranks"] is None and tiny.to_dict()["scores"] == [0.1, 0.5]


def test_scorer_validation() -> None:
    with pytest.raises(ValueError, match="sigma"):
        ConformalScorer(np.zeros(2), np.array([1.0, 0.0]), [1.0])
    with pytest.raises(ValueError, match="non-empty"):
        ConformalScorer(np.zeros(2), np.ones(2), [])
    s = ConformalScorer(np.zeros(2), np.ones(2), [1.0])
    with pytest.raises(ValueError, match="actions must be"):
        s.scores(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="missing key"):
        ConformalScorer.from_dict({"mu": [0.0]})
