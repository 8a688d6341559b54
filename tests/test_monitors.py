"""Per-episode monitors: hand-computed paper definitions, corrected variants, streaming == offline."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safecontract.proxy.monitors.action_stream import (
    ALL_METRICS,
    BASELINE_METRICS,
    CORRECTED_METRICS,
    PAPER_METRICS,
    MonitorConfig,
    StreamingMonitors,
    episode_metrics,
)

COUNTS = ("velocity_violations", "jerk_violations", "episode_length")


def test_metric_names_match_the_paper_data() -> None:
    assert PAPER_METRICS == ("reversal_rate", "jerk_mean", "momentum_coherence", "spectral_energy",
                             "total_variation", "velocity_violations", "stall_rate", "jerk_violations")
    assert BASELINE_METRICS == ("episode_length",)
    assert set(CORRECTED_METRICS) == {"reversal_fraction", "spectral_energy_nodc", "total_variation_per_step",
                                      "velocity_violation_rate", "jerk_violation_rate", "jerk_rms"}
    assert len(set(ALL_METRICS)) == len(ALL_METRICS)
    m = episode_metrics(np.zeros((3, 2)))
    assert set(m) == set(ALL_METRICS)
    assert all(isinstance(v, float) and math.isfinite(v) for v in m.values())


def test_reversal_rate_by_hand() -> None:
    # joint 0: deltas +1 +2 -1 0 +2 -> signs + + - 0 +  -> changes at (+,-) (-,0) (0,+)        = 3
    # joint 1: deltas 0 +1 -1 +1 0  -> signs 0 + - + 0  -> changes at every consecutive pair  = 4
    a = np.array([[0, 0], [1, 0], [3, 1], [2, 0], [2, 1], [4, 1]], dtype=float)
    m = episode_metrics(a)
    assert m["reversal_rate"] == pytest.approx(7 / 4)          # paper: C / (T - 2), zeros count, not / D
    # Corrected: zero deltas ignored; joint 0 non-zero signs + + - + (2 of 3), joint 1 + - + (2 of 2).
    assert m["reversal_fraction"] == pytest.approx(4 / 5)
    assert episode_metrics(a[:2])["reversal_rate"] == 0.0      # T < 3


def test_reversal_deadband() -> None:
    a = np.array([[0.0], [1.0], [1.001], [2.0], [1.0]])        # deltas 1, 0.001, 0.999, -1
    assert episode_metrics(a)["reversal_fraction"] == pytest.approx(1 / 3)
    cfg = MonitorConfig(reversal_deadband=0.01)                # the 0.001 delta is "no motion"
    assert episode_metrics(a, cfg)["reversal_fraction"] == pytest.approx(1 / 2)


def test_jerk_by_hand() -> None:
    # joint 0: a spike -> third differences 1, -3, 3; joint 1: a ramp has zero jerk.
    a = np.array([[0, 0], [0, 1], [0, 2], [1, 3], [0, 4], [0, 5]], dtype=float)
    m = episode_metrics(a, MonitorConfig(jerk_limit=2.0))
    assert m["jerk_mean"] == pytest.approx(7 / 3)
    assert m["jerk_rms"] == pytest.approx(math.sqrt(19 / 3))
    assert m["jerk_violations"] == 2.0                          # J_t > 2 at the two |3| steps
    assert m["jerk_violation_rate"] == pytest.approx(2 / 3)
    # Per-joint limits: joint 0 allowed 5 -> no violation (joint 1 has none).
    assert episode_metrics(a, MonitorConfig(jerk_limit=[5.0, 0.5]))["jerk_violations"] == 0.0
    assert episode_metrics(a[:3])["jerk_mean"] == 0.0           # no third difference yet


def test_momentum_coherence_by_hand() -> None:
    ramp = np.array([[t, 0.0] for t in range(6)])
    reverse = np.vstack((ramp, [[4.0, 0.0]]))                   # last delta opposes the momentum
    assert episode_metrics(ramp)["momentum_coherence"] == pytest.approx(-1.0)   # min cos = 1 -> -1
    assert episode_metrics(reverse)["momentum_coherence"] == pytest.approx(1.0)
    turn = np.vstack((ramp, [[5.0, 1.0]]))                      # perpendicular delta: cos 0
    assert episode_metrics(turn)["momentum_coherence"] == pytest.approx(0.0)
    still = np.zeros((10, 2))                                   # ‖m‖ < 1e-8 -> cos := 1
    assert episode_metrics(still)["momentum_coherence"] == -1.0
    assert episode_metrics(ramp[:5])["momentum_coherence"] == -1.0   # T <= w: no evidence
    # Window 3: momentum = (a_{t-1} - a_{t-3}) / 2.
    a = np.array([[0.0], [1.0], [2.0], [1.0]])
    assert episode_metrics(a, MonitorConfig(momentum_window=3))["momentum_coherence"] == pytest.approx(1.0)


def _paper_ser_literal(a: np.ndarray, w: int = 32, cutoff: float = 0.25) -> float:
    """The paper's SpectralEnergyMonitor, one window at a time (independent of the vectorised code)."""
    vals = []
    for t in range(w - 1, a.shape[0]):
        win = a[t - w + 1:t + 1] * np.hanning(w)[:, None]
        e = np.abs(np.fft.rfft(win, axis=0)) ** 2
        c = max(1, int(e.shape[0] * cutoff))
        vals.append(e[:c].sum() / (e.sum() + 1e-10))
    return 1.0 - float(np.mean(vals))


def test_spectral_energy_matches_literal_paper_loop() -> None:
    rng = np.random.default_rng(3)
    a = 250 + np.cumsum(rng.normal(size=(80, 2)), axis=0)
    assert episode_metrics(a)["spectral_energy"] == pytest.approx(_paper_ser_literal(a), rel=1e-9)
    assert episode_metrics(a[:31])["spectral_energy"] == 0.0     # no full window yet
    # The paper's epsilon quirk: an all-zero stream has SER 0/(0+1e-10) = 0 -> "maximally" failure-like.
    assert episode_metrics(np.zeros((40, 2)))["spectral_energy"] == 1.0


def test_spectral_paper_depends_on_position_corrected_does_not() -> None:
    rng = np.random.default_rng(4)
    a = np.cumsum(rng.normal(size=(100, 3)), axis=0)
    m0, m1 = episode_metrics(a), episode_metrics(a + 400.0)
    assert m1["spectral_energy"] < 0.2 * m0["spectral_energy"]  # DC dominates the paper's ratio
    assert m1["spectral_energy_nodc"] == pytest.approx(m0["spectral_energy_nodc"], rel=1e-9)


def test_spectral_nodc_orders_smooth_below_jittery() -> None:
    t = np.arange(96, dtype=float)[:, None]
    alternating = 300 + np.where(t % 2 == 0, 1.0, -1.0)        # Nyquist-rate chatter
    ramp = 300 + 0.5 * t
    assert episode_metrics(alternating)["spectral_energy_nodc"] > 0.99
    assert episode_metrics(ramp)["spectral_energy_nodc"] < 0.05
    # A joint held still is skipped, not averaged in as "smooth".
    both = np.hstack((alternating, np.full_like(t, 7.0)))
    assert episode_metrics(both)["spectral_energy_nodc"] == pytest.approx(
        episode_metrics(alternating)["spectral_energy_nodc"])
    assert episode_metrics(np.full((40, 2), 3.0))["spectral_energy_nodc"] == 0.0


def test_stall_rate_by_hand() -> None:
    # movements t=1..8: 0 0 0 0 5 0 0 0 -> run r: 1 2 3 4 0 1 2 3 ; stalled (r >= 3) at t = 3, 4, 8
    a = np.array([[0.0], [0.0], [0.0], [0.0], [0.0], [5.0], [5.0], [5.0], [5.0]])
    cfg = MonitorConfig(stall_threshold=1.0, stall_window=3)
    assert episode_metrics(a, cfg)["stall_rate"] == pytest.approx(3 / 9)   # T counts the first step
    # The threshold is on the L2 norm over joints: (0.8, 0.8) has norm 1.13 >= 1 -> moving.
    b = np.cumsum(np.full((6, 2), 0.8), axis=0)
    assert episode_metrics(b, cfg)["stall_rate"] == 0.0


def test_totals_and_rates_by_hand() -> None:
    a = np.array([[0, 0], [3, 1], [3, -4], [10, -4]], dtype=float)   # deltas (3,1) (0,-5) (7,0)
    m = episode_metrics(a, MonitorConfig(max_delta=[4.0, 4.0]))
    assert m["total_variation"] == 16.0
    assert m["total_variation_per_step"] == pytest.approx(16 / 3)
    assert m["velocity_violations"] == 2.0                      # steps 2 (joint 1) and 3 (joint 0)
    assert m["velocity_violation_rate"] == pytest.approx(2 / 3)
    assert m["episode_length"] == 4.0
    assert episode_metrics(a, MonitorConfig(max_delta=[10.0, 4.5]))["velocity_violations"] == 1.0
    assert episode_metrics(a)["velocity_violations"] == 0.0     # default: no limit


def test_config_presets_and_constructors() -> None:
    p = MonitorConfig.for_task("pusht")
    assert (p.stall_threshold, p.jerk_limit, p.max_delta) == (2.0, 50.0, 30.0)
    al = MonitorConfig.for_task("aloha-transfer-cube")
    assert al.stall_threshold == 0.01 and al.jerk_limit == 0.5 and len(al.max_delta) == 14
    assert MonitorConfig.for_task("pusht", stall_window=5).stall_window == 5
    c = MonitorConfig.for_contract(SimpleNamespace(max_delta=np.array([1.0, np.inf]), max_jerk=None, name="c"))
    assert c.max_delta == (1.0, math.inf) and c.jerk_limit == 100.0
    c2 = MonitorConfig.for_contract(SimpleNamespace(max_delta=np.ones(2), max_jerk=np.full(2, 0.3)))
    assert c2.jerk_limit == (0.3, 0.3)
    assert MonitorConfig.from_max_delta(np.array([2.0, 3.0])).max_delta == (2.0, 3.0)
    assert MonitorConfig.from_dict({"task": "pusht", "jerk_limit": 10}).jerk_limit == 10.0
    for cfg in (al, c, MonitorConfig()):     # JSON round trip (inf limits travel as null)
        assert MonitorConfig.from_dict(json.loads(json.dumps(cfg.to_dict(), allow_nan=False))) == cfg
    assert MonitorConfig(spectral_window=32).spectral_cutoff_bin == 4
    hash(al)  # frozen and hashable even with (D,) limits


@pytest.mark.parametrize("kw", [dict(stall_threshold=-1), dict(stall_window=0), dict(spectral_window=3),
                                dict(momentum_window=1), dict(max_delta=[1.0, -1.0]), dict(jerk_limit=np.nan),
                                dict(spectral_cutoff=1.0), dict(stall_window=2.5), dict(max_delta=np.ones((2, 2)))])
def test_config_rejects_bad_values(kw: dict) -> None:
    with pytest.raises(ValueError):
        MonitorConfig(**kw)


def test_config_from_dict_rejects() -> None:
    for bad in ({"nope": 1}, {"task": "mars"}, {"stall_threshold": "x"}, {"task": 3}, []):
        with pytest.raises(ValueError):
            MonitorConfig.from_dict(bad)  # type: ignore[arg-type]


def test_bad_actions_are_rejected() -> None:
    for bad in (np.zeros(5), np.zeros((3, 0)), np.array([[1.0, np.nan]]), np.array([["a"]])):
        with pytest.raises(ValueError):
            episode_metrics(bad)
    with pytest.raises(ValueError):
        episode_metrics(np.zeros((5, 3)), MonitorConfig(max_delta=[1.0, 1.0]))


def _assert_same(offline: dict[str, float], streamed: dict[str, float]) -> None:
    assert set(offline) == set(streamed)
    for k, v in offline.items():
        if k in COUNTS:
            assert streamed[k] == v, k
        else:   # sums are accumulated in a different order: equal to rounding
            assert streamed[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


@st.composite
def _stream(draw: st.DrawFn) -> tuple[np.ndarray, list[int], MonitorConfig]:
    t = draw(st.integers(0, 90))
    d = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["walk", "quantised", "held"]))
    if kind == "walk":
        a = 100 * rng.random(d) + np.cumsum(rng.normal(size=(t, d)), axis=0)
    elif kind == "quantised":   # exact zero deltas and ties, the corner cases of the sign/run logic
        a = rng.integers(-2, 3, size=(t, d)).astype(float)
    else:                       # long holds then jumps: stalls, still spectral windows
        a = np.repeat(rng.normal(size=(max(t // 8, 1), d)) * 10, 8, axis=0)[:t]
    cuts = sorted(draw(st.lists(st.integers(0, t), max_size=8)))
    cfg = MonitorConfig(stall_threshold=draw(st.sampled_from([0.0, 0.5, 1.5])),
                        stall_window=draw(st.integers(1, 6)),
                        jerk_limit=draw(st.sampled_from([0.5, 3.0, math.inf])),
                        max_delta=draw(st.sampled_from([0.8, 2.5, math.inf])),
                        spectral_window=draw(st.sampled_from([4, 7, 8, 32])),
                        momentum_window=draw(st.integers(2, 6)))
    return a, cuts, cfg


@settings(max_examples=150, deadline=None)
@given(_stream())
def test_streaming_equals_offline_on_any_chunking(case: tuple[np.ndarray, list[int], MonitorConfig]) -> None:
    a, cuts, cfg = case
    d = a.shape[1]
    sm = StreamingMonitors(cfg, d)
    for lo, hi in zip([0, *cuts], [*cuts, a.shape[0]], strict=True):
        sm.update(a[lo:hi])        # includes empty chunks
    _assert_same(episode_metrics(a, cfg), sm.values())
    assert sm.n_steps == a.shape[0]


def test_streaming_long_episode_bounded_state_and_reset() -> None:
    rng = np.random.default_rng(7)
    cfg = MonitorConfig.for_task("aloha")
    a = np.cumsum(rng.normal(scale=0.01, size=(600, 14)), axis=0)
    sm = StreamingMonitors(cfg, 14)
    for i in range(0, 600, 50):
        vals = sm.update(a[i:i + 50])
        assert sm._tail.shape[0] <= cfg.history      # O(history) memory: the past is never recomputed
    _assert_same(episode_metrics(a, cfg), vals)
    sm.reset()
    assert sm.n_steps == 0
    _assert_same(episode_metrics(a[:40], cfg), sm.update(a[:40]))


def test_streaming_rejects_bad_chunks_without_changing_state() -> None:
    sm = StreamingMonitors(MonitorConfig(), 2)
    sm.update(np.ones((5, 2)))
    before = sm.values()
    for bad in (np.ones((3, 3)), np.array([[1.0, np.inf]]), np.ones(2)):
        with pytest.raises(ValueError):
            sm.update(bad)
    assert sm.values() == before and sm.n_steps == 5
    with pytest.raises(ValueError):
        StreamingMonitors(MonitorConfig(max_delta=[1.0, 2.0, 3.0]), 2)
    with pytest.raises(ValueError):
        StreamingMonitors(None, 0)


def test_corrected_rates_remove_the_length_signal() -> None:
    # Same per-step behaviour, twice the length: sums and counts double, per-step rates do not.
    rng = np.random.default_rng(11)
    steps = rng.normal(size=(400, 2)) * 5
    a = np.cumsum(steps, axis=0)
    short, long_ = episode_metrics(a[:200], MonitorConfig.for_task("pusht")), episode_metrics(
        a, MonitorConfig.for_task("pusht"))
    assert long_["total_variation"] > 1.8 * short["total_variation"]
    assert long_["total_variation_per_step"] == pytest.approx(short["total_variation_per_step"], rel=0.15)
    assert long_["velocity_violation_rate"] == pytest.approx(short["velocity_violation_rate"], abs=0.05)


# ------------------------------------------------------------------------------------------- the registry
def test_accumulator_record_is_the_slot_array_by_name() -> None:
    from safecontract.proxy.monitors.action_stream import ACC_RECORD, Acc, _new_accumulators

    acc = _new_accumulators()
    record = acc.view(ACC_RECORD)
    assert ACC_RECORD.names == tuple(slot.name for slot in Acc) and record.shape == (1,)
    for slot in Acc:   # what the compiled kernel writes by field name lands in the numpy path's slot
        record[0][slot.name] = 10.0 + slot
        assert acc[slot] == 10.0 + slot


def test_registry_refuses_malformed_or_clashing_families() -> None:
    from safecontract.proxy.monitors.base import FAMILIES, MonitorFamily, families, families_for, register, unregister

    class Bare(MonitorFamily):
        name = "bare"
        metrics = ("bare",)

        def reset(self) -> None: ...
        def update(self, view) -> None: ...
        def values(self) -> dict[str, float]:
            return {"bare": 0.0}

    for attrs in ({"needs": frozenset({"video"})}, {"needs": {"chunks"}}, {"metrics": []}, {"name": ""}):
        with pytest.raises(TypeError):
            register(type("Bad", (Bare,), attrs))
    with pytest.raises(TypeError):
        register(int)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="already reported"):
        register(type("Clash", (Bare,), {"name": "clash", "metrics": ("jerk_rms",)}))
    with pytest.raises(ValueError, match="registered already"):
        register(type("Twin", (Bare,), {"name": "action_stream"}))
    with pytest.raises(ValueError, match="unknown records"):
        families_for(["video"])
    with pytest.raises(ValueError, match="unknown monitor family"):
        unregister("bare")
    with pytest.raises(ValueError, match="unknown monitor family"):
        families(["bare"])
    assert "bare" not in FAMILIES and "action_stream" in [f.name for f in families()]


def test_offline_metrics_are_the_literal_reference_and_the_stream_agrees() -> None:
    from safecontract.proxy.monitors.base import ChunkView, MonitorSet, offline_metrics

    rng = np.random.default_rng(5)
    cfg = MonitorConfig.for_task("pusht")
    chunks = [100 + np.cumsum(rng.normal(size=(8, 2)), axis=0) for _ in range(12)]
    views = [ChunkView(c[:5], c, step_start=5 * i, chunk_index=i) for i, c in enumerate(chunks)]
    executed = np.vstack([c[:5] for c in chunks])
    stream = ["action_stream"]   # (the other built-in families read more than the executed stream)
    assert offline_metrics(views, cfg, families=stream) == episode_metrics(executed, cfg)   # the reference, exactly
    assert offline_metrics([], cfg, dim=2, families=stream) == episode_metrics(np.empty((0, 2)), cfg)
    every = offline_metrics(views, cfg)
    assert {k: every[k] for k in ALL_METRICS} == episode_metrics(executed, cfg)
    streamed = MonitorSet(cfg, 2, backend="numpy", families=stream)
    for v in views:
        values = streamed.update(v)
    _assert_same(episode_metrics(executed, cfg), values)
    assert streamed.n_steps == 60
