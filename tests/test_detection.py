"""Failure detection scored as the literature does: TPR / FPR at the calibrated threshold, balanced accuracy per
shift, leads, AUROC among still-running episodes, AND / OR pairs and the length-only alarm, on hand-built traces."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safecontract.proxy.alarm.policy_calibration import EpisodeTrace
from safecontract.proxy.selection.detection import (
    combine_alarms,
    detection_markdown,
    length_only_hazard,
    length_only_rate,
    score_detection,
)
from safecontract.proxy.selection.stats import auroc, wilson_ci

STEPS = (0, 100, 200)


def _tr(success: bool, length: int, a: list[float], b: list[float] | None = None,
        steps: tuple[int, ...] = STEPS) -> EpisodeTrace:
    return EpisodeTrace(success, length, np.array(steps[: len(a)]),
                        {"a": a, "b": b if b is not None else [0.0] * len(a)})


def _calibration(n: int = 20, length: int = 100) -> list[EpisodeTrace]:
    """n successes whose maxima of a and b are 1..n: at β = 0.1 and n = 20 both thresholds are 19."""
    return [_tr(True, length, [0.0, float(i)], [0.0, float(i)], steps=(0, 50)) for i in range(1, n + 1)]


def test_and_or_combination_timing() -> None:
    assert combine_alarms(40, 70, "+") == 70 and combine_alarms(40, 70, "|") == 40
    assert combine_alarms(40, None, "+") is None and combine_alarms(40, None, "|") == 40
    assert combine_alarms(None, 70, "|") == 70 and combine_alarms(None, None, "|") is None
    with pytest.raises(ValueError):
        combine_alarms(1, 2, "&")
    # Through the scoring: a crosses at step 40, b at 70, on a shifted failure of 300 steps.
    steps = (0, 40, 70)
    fail = EpisodeTrace(False, 300, np.array(steps), {"a": [0.0, 50.0, 50.0], "b": [0.0, 0.0, 50.0]})
    succ = _tr(True, 300, [0.0, 0.0, 0.0])
    out = score_detection(_calibration(), [succ], {"x=1": [fail]}, beta=0.1)
    mons = out["shifts"]["x=1"]["monitors"]
    assert mons["a"]["lead_steps_median"] == 260 and mons["b"]["lead_steps_median"] == 230
    assert mons["a+b"]["lead_steps_median"] == 230  # both: at the later crossing (70)
    assert mons["a|b"]["lead_steps_median"] == 260  # either: at the earlier crossing (40)


def _hand_built(**kw) -> dict:
    # In distribution: 4 successes (a alarms on two of them, b on none), 2 failures (a alarms on one).
    test = [_tr(True, 300, [0.0, 5.0, 5.0]), _tr(True, 300, [0.0, 25.0, 25.0]),
            _tr(True, 300, [0.0, 10.0, 10.0]), _tr(True, 300, [0.0, 0.0, 30.0]),
            _tr(False, 300, [0.0, 0.0, 20.0]), _tr(False, 300, [0.0, 0.0, 0.0])]
    # Shifted world: 4 failures of 300 steps, 1 success of 250 on which a alarms.
    shifted = [_tr(False, 300, [20.0, 20.0, 20.0], [0.0, 0.0, 50.0]),   # a at 0,   b at 200
               _tr(False, 300, [0.0, 20.0, 20.0], [0.0, 50.0, 50.0]),   # a at 100, b at 100
               _tr(False, 300, [0.0, 0.0, 20.0], [0.0, 0.0, 0.0]),      # a at 200, b never
               _tr(False, 300, [0.0, 0.0, 0.0], [0.0, 0.0, 50.0]),      # a never,  b at 200
               _tr(True, 250, [0.0, 30.0, 30.0])]
    return score_detection(_calibration(), test, {"block_scale=1.4": shifted}, beta=0.1,
                           expert_success={"block_scale=1.4": 0.9}, **kw)


def test_tpr_fpr_balanced_accuracy_and_lead_on_a_hand_built_set() -> None:
    out = _hand_built()
    assert (out["calibration_episodes"], out["test_episodes"], out["calibrated_on"]) == (20, 6, "successes")
    assert out["calibration"]["thresholds"] == {"a": 19.0, "b": 19.0}
    ind = out["in_distribution"]
    assert ind["success"] == pytest.approx(4 / 6)
    assert ind["monitors"]["a"]["tpr_id"] == 0.5 and ind["monitors"]["a"]["fpr_id"] == 0.5
    assert ind["monitors"]["a"]["fpr_id_ci"] == pytest.approx(list(wilson_ci(2, 4)))
    assert ind["monitors"]["b"]["tpr_id"] == 0.0 and ind["monitors"]["b"]["fpr_id"] == 0.0

    w = out["shifts"]["block_scale=1.4"]
    assert w["success"] == pytest.approx(0.2) and w["expert_success"] == 0.9
    m = w["monitors"]
    # a: 3/4 failures alarmed, leads 300, 200, 100; FPR on in-distribution successes 2/4.
    assert m["a"]["tpr_shift"] == 0.75 and m["a"]["tpr_shift_ci"] == pytest.approx(list(wilson_ci(3, 4)))
    assert m["a"]["fpr_id"] == 0.5 and m["a"]["fpr_shift"] == 1.0
    assert m["a"]["balanced_accuracy"] == pytest.approx((0.75 + 0.5) / 2)
    assert m["a"]["lead_steps_median"] == 200
    # b: 3/4 alarmed (leads 100, 200, 100), never on an in-distribution success.
    assert m["b"]["tpr_shift"] == 0.75 and m["b"]["fpr_id"] == 0.0 and m["b"]["fpr_shift"] == 0.0
    assert m["b"]["balanced_accuracy"] == pytest.approx(0.875) and m["b"]["lead_steps_median"] == 100
    # a+b: both crossed on failures 1 (at 200) and 2 (at 100): TPR 2/4, leads 100, 200; no false alarm.
    assert m["a+b"]["tpr_shift"] == 0.5 and m["a+b"]["fpr_id"] == 0.0
    assert m["a+b"]["balanced_accuracy"] == pytest.approx(0.75) and m["a+b"]["lead_steps_median"] == 150
    # a|b: every failure (at 0, 100, 200, 200: leads 300, 200, 100, 100); a's false alarms.
    assert m["a|b"]["tpr_shift"] == 1.0 and m["a|b"]["fpr_id"] == 0.5
    assert m["a|b"]["balanced_accuracy"] == pytest.approx(0.75) and m["a|b"]["lead_steps_median"] == 150
    assert m["a|b"]["alarmed_failures"] == 4 and m["a|b"]["failures"] == 4
    assert w["best"] == "b"
    assert w["best_early"] == "b" and out["early_lead"] == 100   # b's median lead is 100 steps
    late = _hand_built(early_lead=101)["shifts"]["block_scale=1.4"]
    assert late["best"] == "b" and late["best_early"] not in (None, "b")
    assert late["monitors"][late["best_early"]]["lead_steps_median"] >= 101
    # JSON-safe and rendered.
    text = json.dumps(out, allow_nan=False)
    assert json.loads(text) == out
    md = detection_markdown(out, policy="diffusion")
    assert "### diffusion: failure detection" in md and "#### `block_scale=1.4`" in md
    assert "| **`b`** | 0.88 |" in md
    assert "| `a\\|b` | 0.75 |" in md  # a pipe inside a cell is escaped
    shift_table = md[md.index("#### `block_scale=1.4`"):]
    assert shift_table.index("**`b`**") < shift_table.index("`a+b`")  # sorted by balanced accuracy
    assert len(detection_markdown(out, top=2).splitlines()) < len(md.splitlines())


def test_pairs_can_be_chosen_or_left_out() -> None:
    test = [_tr(True, 300, [0.0]), _tr(False, 300, [30.0])]
    out = score_detection(_calibration(), test, {}, pairs=())
    assert set(out["in_distribution"]["monitors"]) == {"a", "b"}
    out = score_detection(_calibration(), test, {}, pairs=[("b", "a")], combine=("+",))
    assert set(out["in_distribution"]["monitors"]) == {"a", "b", "b+a"}
    with pytest.raises(ValueError):
        score_detection(_calibration(), test, {}, pairs=[("a", "c")])


def test_auroc_among_running_episodes_excludes_finished_ones_and_later_values() -> None:
    steps = (0, 120)
    test = [EpisodeTrace(False, 300, np.array([0]), {"a": [5.0], "b": [0.0]}),
            EpisodeTrace(False, 300, np.array(steps), {"a": [0.0, 50.0], "b": [0.0, 0.0]}),  # 50 known at 120
            EpisodeTrace(True, 80, np.array([0]), {"a": [9.0], "b": [0.0]}),                 # ends at step 80
            EpisodeTrace(True, 250, np.array([0]), {"a": [1.0], "b": [0.0]}),
            EpisodeTrace(True, 250, np.array([0]), {"a": [1.0], "b": [0.0]})]
    shifted = [EpisodeTrace(False, 300, np.array([0]), {"a": [5.0], "b": [0.0]})]
    out = score_detection(_calibration(), test, {"damping=0.5": shifted}, steps=(50, 100, 150, 250))
    au = out["in_distribution"]["monitors"]["a"]["auroc_at"]
    # Step 50: failures {5, 0} vs successes {9, 1, 1}: (2 + 0) / 6.
    assert au["50"] == pytest.approx(1 / 3)
    # Step 100: the 80-step success has ended; the second failure's 50 is not known yet: {5, 0} vs {1, 1}.
    assert au["100"] == pytest.approx(0.5)
    # Step 150: {5, 50} vs {1, 1}.
    assert au["150"] == pytest.approx(1.0)
    # Step 250: no success is still running (250 is not > 250).
    assert au["250"] is None
    # Under a shift: the shifted failures against the in-distribution successes still running.
    sau = out["shifts"]["damping=0.5"]["monitors"]["a"]["auroc_at"]
    assert sau["50"] == pytest.approx(2 / 3) and sau["100"] == 1.0 and sau["250"] is None
    # A pair is scored through the calibration maxima's CDF (b is 0 everywhere: below every calibration maximum).
    assert out["in_distribution"]["monitors"]["a|b"]["auroc_at"]["150"] == pytest.approx(1.0)
    assert out["in_distribution"]["monitors"]["a+b"]["auroc_at"]["150"] == pytest.approx(0.5)


def test_running_auroc_equals_stats_auroc_of_the_running_maxima() -> None:
    rng = np.random.default_rng(11)
    test = []
    for i in range(40):
        length = int(rng.integers(60, 300))
        steps = np.arange(0, length, 8)
        test.append(EpisodeTrace(i % 3 == 0, length, steps, {"a": rng.normal(size=steps.size),
                                                             "b": rng.integers(0, 3, steps.size).astype(float)}))
    out = score_detection(_calibration(), test, {}, pairs=())
    for name in ("a", "b"):
        for s in (50, 100, 150, 200):
            run = [t for t in test if t.length > s]
            f = [t.running_max(name, s) for t in run if not t.success]
            g = [t.running_max(name, s) for t in run if t.success]
            assert out["in_distribution"]["monitors"][name]["auroc_at"][str(s)] == pytest.approx(auroc(f, g)), (name, s)


def test_length_only_alarm_is_calibrated_and_separates_only_by_length() -> None:
    rng = np.random.default_rng(5)
    cal_lengths = rng.integers(60, 300, size=40)
    h = length_only_hazard(cal_lengths, 0.1)
    assert length_only_rate(cal_lengths, h) == pytest.approx(0.1, abs=1e-6)
    assert abs(np.mean(1 - (1 - h) ** cal_lengths.astype(float)) - 0.1) < 1e-6

    calibration = [_tr(True, int(t), [0.0, float(i % 20)], steps=(0, 50)) for i, t in enumerate(cal_lengths)]
    # Same lengths for failures and successes: expected TPR = expected FPR, balanced accuracy exactly 0.5 ...
    same = rng.integers(60, 300, size=30)
    test = [_tr(True, int(t), [0.0]) for t in same] + [_tr(False, 300, [0.0])]
    shifted = [_tr(False, int(t), [0.0]) for t in same]
    out = score_detection(calibration, test, {"cog=0,45": shifted}, pairs=())
    lo = out["in_distribution"]["length_only"]
    # the monitors' own budget on their 40 basis episodes: at most n − k exceed the k-th maximum
    assert out["calibration"]["rank"] == 37
    assert lo["fpr_calibration"] == pytest.approx((40 - 37) / 40, abs=1e-6)
    assert out["shifts"]["cog=0,45"]["length_only_balanced_accuracy"] == pytest.approx(0.5, abs=1e-12)
    # ... and ~0.5 on another draw of the same lengths.
    other = [_tr(False, int(t), [0.0]) for t in rng.integers(60, 300, size=200)]
    out = score_detection(calibration, test, {"x=1": other}, pairs=())
    assert abs(out["shifts"]["x=1"]["length_only_balanced_accuracy"] - 0.5) < 0.03
    # Failures that last longer look "detected" by length alone: what the check guards against.
    short = [_tr(True, 100, [0.0, float(i)], steps=(0, 50)) for i in range(1, 21)]
    test = [_tr(True, 100, [0.0]) for _ in range(10)]
    out = score_detection(short, test, {"block_scale=1.4": [_tr(False, 300, [0.0]) for _ in range(10)]}, pairs=())
    h = out["in_distribution"]["length_only"]["hazard"]
    assert out["calibration"]["rank"] == 19                    # n = 20 at beta 0.1: budget (20 − 19) / 20
    assert (1 - h) ** 100 == pytest.approx(0.95)
    expected = 0.5 * ((1 - 0.95**3) + 0.95)  # TPR 1 − (1 − h)^300 = 1 − 0.95³; 1 − FPR = 0.95
    w = out["shifts"]["block_scale=1.4"]
    assert w["length_only_balanced_accuracy"] == pytest.approx(expected) and expected > 0.54
    assert w["length_only"]["fpr_id"] == pytest.approx(0.05)


def test_too_few_successes_fall_back_to_all_in_distribution_rollouts() -> None:
    calibration = _calibration(5) + [_tr(False, 300, [0.0, float(100 + i)], steps=(0, 50)) for i in range(25)]
    test = [_tr(True, 300, [0.0]), _tr(False, 300, [0.0, 0.0, 200.0])]
    out = score_detection(calibration, test, {}, pairs=())
    assert out["calibrated_on"] == "all_in_distribution" and out["calibration"]["n_episodes"] == 30
    assert any("all 30 in-distribution rollouts" in w for w in out["warnings"])
    assert out["calibration"]["thresholds"]["a"] == 122.0  # rank 28 of 1..5, 100..124
    assert out["in_distribution"]["monitors"]["a"]["tpr_id"] == 1.0
    # The length-only alarm rests on the same 30 episodes, with the thresholds' budget (30 − 28) / 30.
    assert out["in_distribution"]["length_only"]["fpr_calibration"] == pytest.approx(2 / 30, abs=1e-6)
    # Without the fallback the alarm cannot fire, and says so.
    strict = score_detection(calibration, test, {}, pairs=(), fallback="none")
    assert strict["calibrated_on"] == "successes" and strict["calibration"]["thresholds"]["a"] is None
    assert strict["in_distribution"]["monitors"]["a"]["tpr_id"] == 0.0
    assert any("can never fire" in w for w in strict["warnings"])
    assert "> warning:" in detection_markdown(strict)
