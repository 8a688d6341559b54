"""CUSUM detectors: the paper's semantics, the LLR CUSUM, and computed ARL checked against simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safecontract.proxy.alarm.cusum import (
    BernoulliCUSUM,
    PaperCUSUM,
    cusum_alarm_probability,
    cusum_arl,
)


def _gaps(det: PaperCUSUM | BernoulliCUSUM) -> np.ndarray:
    """Run lengths between consecutive alarms (renewal: alarms reset S to 0), the first from step 0."""
    steps = np.asarray(det.alarm_steps)
    return np.diff(np.concatenate(([-1], steps)))


def test_paper_cusum_by_hand() -> None:
    c = PaperCUSUM(k=0.25, h=1.0)
    # x: 1 -> S 0.75 ; 1 -> 1.5 > 1 alarm, reset 0 ; 0 -> 0 ; 1 -> 0.75 ; 0 -> 0.5 ; 1 -> 1.25 alarm
    fired = [c.update(x) for x in (True, True, False, True, False, True)]
    assert fired == [False, True, False, False, False, True]
    assert c.alarm_steps == [1, 5] and c.n_alarms == 2 and c.statistic == 0.0
    c.update([True])
    assert c.statistic == pytest.approx(0.75)
    c.reset()
    assert (c.statistic, c.n_alarms, c.n_steps) == (0.0, 0, 0)
    # Strict ">": reaching exactly h does not alarm.
    c = PaperCUSUM(k=0.5, h=1.0)
    assert not c.update([1, 1]) and c.statistic == 1.0
    assert c.update([1])


def test_paper_cusum_matches_float_recursion_where_floats_are_exact() -> None:
    # k = 1/4 and h = 2.5 are exact binary fractions, so the literal float recursion has no rounding.
    rng = np.random.default_rng(0)
    x = rng.random(20_000) < 0.3
    c = PaperCUSUM(k=0.25, h=2.5)
    c.update(x)
    s, alarms = 0.0, []
    for t, xi in enumerate(x):
        s = max(0.0, s + xi - 0.25)
        if s > 2.5:
            alarms.append(t)
            s = 0.0
    assert c.alarm_steps == alarms and len(alarms) > 100


def test_integer_arl_closed_forms() -> None:
    # Alarm on the first exceedance: geometric, ARL = 1/p.
    assert cusum_arl(0.2, up=1, down=1, h=1) == pytest.approx(5.0)
    # No down-drift, need 3 exceedances: negative binomial, ARL = 3/p.
    assert cusum_arl(0.25, up=1, down=0, h=3) == pytest.approx(12.0)
    assert cusum_arl(0.0, up=1, down=1, h=3) == math.inf
    assert cusum_alarm_probability(0.2, 1, 1, 1, n_steps=3) == pytest.approx(1 - 0.8**3)


def test_paper_cusum_arl_computed_vs_simulated() -> None:
    c = PaperCUSUM(k=0.05, h=3.0)
    computed = c.arl(0.05)
    assert 230 < computed < 250          # the paper's docstring claims exp(h)/k ≈ 402; its real ARL is ~240
    assert computed < math.exp(3.0) / 0.05 * 0.7
    rng = np.random.default_rng(1)
    c.update(rng.random(1_500_000) < 0.05)
    g = _gaps(c)
    se = g.std(ddof=1) / math.sqrt(g.size)
    assert abs(g.mean() - computed) < 4 * se and se / computed < 0.02
    # Within a 300-step episode the paper's default alarms more often than not on a healthy stream.
    p300 = c.alarm_probability(0.05, 300)
    assert p300 > 0.5
    streams = rng.random((20_000, 300)) < 0.05
    # Vectorised float recursion (tolerance for rounding), first alarm within 300 steps.
    s = np.zeros(streams.shape[0])
    alarmed = np.zeros(streams.shape[0], bool)
    for t in range(300):
        s = np.maximum(0.0, s + streams[:, t] - 0.05)
        alarmed |= s > 3.0 + 1e-9
    se_p = math.sqrt(p300 * (1 - p300) / streams.shape[0])
    assert abs(alarmed.mean() - p300) < 4 * se_p


def test_bernoulli_cusum_for_arl_is_minimal_and_matches_simulation() -> None:
    det = BernoulliCUSUM.for_arl(0.05, 0.15, target_arl0=400)
    assert det.arl0 >= 400
    lat = det.lattice
    assert cusum_arl(0.05, lat["up"], lat["down"], lat["alarm_units"] - 1) < 400   # minimal
    assert det.arl1 < det.arl0 / 10
    assert det.threshold == pytest.approx(lat["alarm_units"] * lat["unit"])
    # The integer step sizes approximate the LLR to within half a unit.
    assert lat["up"] * lat["unit"] == pytest.approx(math.log(3.0), abs=lat["unit"] / 2)
    assert -lat["down"] * lat["unit"] == pytest.approx(math.log(0.85 / 0.95))
    rng = np.random.default_rng(2)
    det.update(rng.random(1_000_000) < 0.05)
    g = _gaps(det)
    se = g.std(ddof=1) / math.sqrt(g.size)
    assert abs(g.mean() - det.arl0) < 4 * se and se / det.arl0 < 0.03
    # Detection delay at p1, from S = 0.
    det.reset()
    det.update(rng.random(200_000) < 0.15)
    g1 = _gaps(det)
    se1 = g1.std(ddof=1) / math.sqrt(g1.size)
    assert abs(g1.mean() - det.arl1) < 4 * se1


def test_bernoulli_cusum_statistic_is_the_scaled_llr() -> None:
    det = BernoulliCUSUM(0.05, 0.5, threshold_units=10_000)
    u = det.lattice["unit"]
    det.update([True, False, False])
    expected = max(0.0, math.log(10) + 2 * math.log(0.5 / 0.95))
    assert det.statistic == pytest.approx(expected, abs=u)
    assert det.summary()["kind"] == "bernoulli_cusum" and det.summary()["n_steps"] == 3


@pytest.mark.parametrize("call", [
    lambda: PaperCUSUM(k=0.0),
    lambda: PaperCUSUM(h=-1.0),
    lambda: PaperCUSUM(k=math.pi / 100),                    # not a small-denominator rational
    lambda: BernoulliCUSUM(0.2, 0.1, 10),
    lambda: BernoulliCUSUM(0.05, 0.15, 0),
    lambda: BernoulliCUSUM.for_arl(0.05, 0.15, 0.5),
    lambda: cusum_arl(1.5, 1, 1, 2),
    lambda: cusum_arl(0.1, 0, 1, 2),
    lambda: PaperCUSUM().update([0.5]),
    lambda: PaperCUSUM().update([[True]]),
])
def test_detect_rejects_bad_input(call) -> None:
    with pytest.raises(ValueError):
        call()
