"""AUROC, Mann–Whitney, bootstrap CI, Holm, Wilson, Fisher."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats as sst

from safecontract.proxy.selection.stats import (
    auroc,
    auroc_rows,
    bootstrap_auroc_ci,
    fisher_exact_p,
    holm,
    mann_whitney_p,
    wilson_ci,
)


def _auroc_pairs(f: np.ndarray, s: np.ndarray) -> float:
    """P(f > s) + ½ P(f = s) over all pairs (definition, brute force)."""
    return float(np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(f, s)]))


def test_auroc_by_hand_and_never_flipped() -> None:
    assert auroc([3, 4], [1, 2]) == 1.0
    assert auroc([1], [2]) == 0.0                      # below chance stays below chance
    assert auroc([1, 2], [1, 2]) == 0.5
    assert auroc([2, 2], [1, 2]) == pytest.approx(0.75)
    rng = np.random.default_rng(0)
    f, s = rng.integers(0, 5, 23).astype(float), rng.integers(0, 5, 31).astype(float)   # many ties
    assert auroc(f, s) == pytest.approx(_auroc_pairs(f, s))
    assert auroc(-f, -s) == pytest.approx(1 - auroc(f, s))
    with pytest.raises(ValueError):
        auroc([], [1.0])
    with pytest.raises(ValueError):
        auroc([np.nan], [1.0])


def test_mann_whitney_is_one_sided_scipy() -> None:
    rng = np.random.default_rng(1)
    f, s = rng.normal(0.5, 1, 40), rng.normal(0, 1, 50)
    assert mann_whitney_p(f, s) == sst.mannwhitneyu(f, s, alternative="greater").pvalue
    assert mann_whitney_p(s, f) > 0.5                  # the wrong direction is not significant
    assert mann_whitney_p([1.0] * 6, [1.0] * 6) == 1.0


def test_vectorised_rank_auroc_equals_scalar() -> None:
    rng = np.random.default_rng(2)
    f = rng.integers(0, 6, (7, 12)).astype(float)
    s = rng.integers(0, 6, (7, 9)).astype(float)
    got = auroc_rows(f, s)
    assert got == pytest.approx([auroc(a, b) for a, b in zip(f, s, strict=True)])


def test_bootstrap_ci_seeded_and_consistent_with_a_loop() -> None:
    rng = np.random.default_rng(3)
    f, s = rng.normal(0.8, 1, 40), rng.normal(0, 1, 60)
    ci = bootstrap_auroc_ci(f, s, resamples=2000, seed=5)
    assert ci == bootstrap_auroc_ci(f, s, resamples=2000, seed=5)
    assert ci[0] < auroc(f, s) < ci[1]
    # A plain loop of stratified resamples with another RNG gives the same interval to Monte-Carlo error.
    r = np.random.default_rng(99)
    loop = [auroc(r.choice(f, f.size), r.choice(s, s.size)) for _ in range(2000)]
    lo, hi = np.percentile(loop, [2.5, 97.5])
    assert ci[0] == pytest.approx(lo, abs=0.02) and ci[1] == pytest.approx(hi, abs=0.02)
    pooled = bootstrap_auroc_ci(f, s, resamples=2000, seed=5, scheme="pooled")
    assert pooled[0] == pytest.approx(lo, abs=0.03) and pooled[1] == pytest.approx(hi, abs=0.03)
    assert bootstrap_auroc_ci([1.0] * 5, [1.0] * 5) == (0.5, 0.5)
    for kw in (dict(resamples=10), dict(scheme="bca"), dict(level=1.0)):
        with pytest.raises(ValueError):
            bootstrap_auroc_ci(f, s, **kw)


def test_holm_by_hand() -> None:
    # sorted .01 .03 .04 -> ×3 ×2 ×1 = .03 .06 .04 -> running max .03 .06 .06
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])
    assert holm([]).size == 0
    with pytest.raises(ValueError):
        holm([0.1, 1.5])


def test_wilson_by_hand_and_against_scipy() -> None:
    lo, hi = wilson_ci(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1.96**2 / (10 + 1.96**2))
    z = sst.norm.ppf(0.975)
    ref = sst.binomtest(48, 100).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson_ci(48, 100, z=z) == pytest.approx((ref.low, ref.high))
    assert wilson_ci(113, 200) == pytest.approx((0.496, 0.632), abs=5e-4)
    for bad in ((5, 4), (-1, 4), (1, 0), (1.5, 4)):
        with pytest.raises(ValueError):
            wilson_ci(*bad)


def test_fisher_two_sided() -> None:
    assert fisher_exact_p(3, 4, 1, 4) == pytest.approx(0.48571, abs=1e-5)   # [[3,1],[1,3]]
    assert fisher_exact_p(113, 200, 116, 200) == pytest.approx(
        sst.fisher_exact([[113, 87], [116, 84]]).pvalue)
    with pytest.raises(ValueError):
        fisher_exact_p(5, 4, 1, 4)
