"""The chunk-consistency, observation-novelty and dynamics-consistency monitor families.

Values checked by hand on tiny streams; fit -> JSON -> same values; unfitted = no-evidence values; streaming
(MonitorSet, SafetyGuard.step) equals offline_metrics; the dynamics residual separates a world whose answer to
the same actions differs (a changed gain); novelty grows with the distance from the reference.
"""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.monitors.base import ChunkView, MonitorSet, families, families_for, offline_metrics
from safecontract.proxy.monitors.chunk_consistency import ChunkConsistency, overlap_disagreement
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.monitors.dynamics_consistency import DynamicsConsistency
from safecontract.proxy.monitors.observation_novelty import MAX_REFERENCE_ROWS, ObservationNovelty
from safecontract.proxy.selection.stats import auroc

CFG = MonitorConfig()
NAMES = ("chunk_consistency", "observation_novelty", "dynamics_consistency")
NO_EVIDENCE = {m: 0.0 for cls in families(NAMES) for m in cls.metrics}


def _views(raws: list[np.ndarray], k: int, observations: list[dict[str, np.ndarray]] | None = None,
           state_key: str | None = None) -> list[ChunkView]:
    """ChunkViews of one episode: K executed per chunk, previous chunk filled in, optional observations (and
    the robot's state: ``observation[state_key]``)."""
    out, prev = [], None
    for i, raw in enumerate(raws):
        obs = observations[i] if observations is not None else None
        state = obs[state_key] if obs is not None and state_key is not None else None
        out.append(ChunkView(raw[:k], raw, prev, 0 if prev is None else k, state, i * k, i, None, obs))
        prev = raw
    return out


def _stream(views: list[ChunkView], params: dict | None = None, dim: int | None = None) -> list[dict[str, float]]:
    ms = MonitorSet(CFG, dim or views[0].raw.shape[1], backend="numpy", families=NAMES, params=params)
    return [dict(ms.update(v)) for v in views]


# ------------------------------------------------------------------------------------ chunk consistency

def test_chunk_consistency_by_hand() -> None:
    c0 = np.array([[0, 0], [1, 0], [2, 0], [3, 0]], float)
    c1 = np.array([[2, 0], [3, 4], [5, 5], [6, 6]], float)    # overlap vs c0[2:]: 0, 4      -> mean 2,   max 4
    c2 = np.array([[8, 9], [6, 6], [0, 0], [0, 0]], float)    # overlap vs c1[2:]: 5, 0      -> mean 2.5, max 5
    c3 = np.array([[0, 0], [3, 4], [9, 9], [9, 9]], float)    # overlap vs c2[2:]: 0, 5      -> mean 2.5, max 5
    c4 = np.array([[9, 9], [9, 10], [1, 1], [1, 1]], float)   # overlap vs c3[2:]: 0, 1      -> mean 0.5, max 1
    assert overlap_disagreement(c0, 2, c1).tolist() == [0.0, 4.0]
    fam = ChunkConsistency(CFG, 2)
    assert fam.values() == {"chunk_consistency_mean": 0.0, "chunk_consistency_max": 0.0,
                            "chunk_consistency_recent": 0.0}
    seen = []
    for v in _views([c0, c1, c2, c3, c4], 2):
        fam.update(v)
        seen.append(fam.values())
    assert seen[0] == {"chunk_consistency_mean": 0.0, "chunk_consistency_max": 0.0, "chunk_consistency_recent": 0.0}
    assert seen[1] == {"chunk_consistency_mean": 2.0, "chunk_consistency_max": 4.0, "chunk_consistency_recent": 2.0}
    assert seen[2] == {"chunk_consistency_mean": 2.25, "chunk_consistency_max": 5.0,
                       "chunk_consistency_recent": 2.25}
    assert seen[4]["chunk_consistency_mean"] == pytest.approx((2 + 2.5 + 2.5 + 0.5) / 4)
    assert seen[4]["chunk_consistency_max"] == 5.0
    assert seen[4]["chunk_consistency_recent"] == pytest.approx((2.5 + 2.5 + 0.5) / 3)   # the last 3 only


def test_chunk_consistency_no_overlap_is_no_evidence() -> None:
    # H = K: the previous chunk was executed to its end, nothing left to compare (the shipped Diffusion's serving)
    raws = [np.full((4, 2), float(i)) for i in range(5)]
    assert _stream(_views(raws, 4))[-1]["chunk_consistency_max"] == 0.0
    # a shorter new chunk bounds the overlap; a longer tail than the new chunk too
    assert overlap_disagreement(np.zeros((8, 1)), 2, np.ones((3, 1))).tolist() == [1.0, 1.0, 1.0]


# ------------------------------------------------------------------------------------ observation novelty

def _obs_episode(xs: list[float]) -> list[ChunkView]:
    raws = [np.zeros((2, 1)) for _ in xs]
    return _views(raws, 1, [{"s": np.array([x])} for x in xs])


def test_observation_novelty_by_hand() -> None:
    ref = [_obs_episode([0.0, 1.0, 2.0, 3.0, 4.0])]       # mean 2, std sqrt(2); k = 5 = every row
    params = ObservationNovelty.fit(ref, CFG, observation_keys=["s"])
    assert params["keys"] == ["s"] and params["dims"] == [1] and params["k"] == 5
    assert params["mean"] == [2.0] and params["std"][0] == pytest.approx(math.sqrt(2))
    near = 3 * math.sqrt(2) / 5       # z = 0: distances sqrt2, 1/sqrt2, 0, 1/sqrt2, sqrt2 -> mean 3 sqrt2 / 5
    far = 5 * math.sqrt(2)            # x = 12 -> z = 10/sqrt2, every row below it: mean = z - mean(z_ref) = 5 sqrt2
    fam = ObservationNovelty(CFG, 1, params=params)
    assert fam.observation_keys() == ("s",)
    for v in _obs_episode([2.0, 12.0, 2.0, 2.0]):
        fam.update(v)
    got = fam.values()
    assert got["observation_novelty"] == pytest.approx((near + far) / 2, abs=1e-5)   # window 3: [n], [n, f], ...
    assert got["observation_novelty_mean"] == pytest.approx((3 * near + far) / 4, abs=1e-5)
    assert got["observation_stagnation"] == 0.0      # a 5-chunk reference has no 5-chunk movement to compare


def test_observation_novelty_grows_with_distance() -> None:
    rng = np.random.default_rng(3)
    ref = [[ChunkView(np.zeros((1, 2)), np.zeros((2, 2)),
                      observation={"a": rng.normal(size=2), "b": rng.normal(size=3)})
            for _ in range(50)] for _ in range(4)]
    params = ObservationNovelty.fit(ref, CFG, observation_keys=["a", "b"], seed=1)
    assert params["dims"] == [2, 3] and len(params["reference"]) == 200
    scores = []
    for r in (0.0, 2.0, 5.0, 20.0):
        fam = ObservationNovelty(CFG, 2, params=params)
        fam.update(ChunkView(np.zeros((1, 2)), np.zeros((2, 2)), observation={"a": np.full(2, r), "b": np.full(3, r)}))
        scores.append(fam.values()["observation_novelty"])
    assert all(b > a for a, b in itertools.pairwise(scores))
    assert scores[-1] > 10 * scores[0]


def test_observation_novelty_stagnation() -> None:
    ref = [_obs_episode([float(i) for i in range(10)])]   # moves 5 units per 5 chunks everywhere
    params = ObservationNovelty.fit(ref, CFG, observation_keys=["s"])
    assert params["progress_move"] == pytest.approx(5 / params["std"][0])
    moving, still, half = (ObservationNovelty(CFG, 1, params=params) for _ in range(3))
    for i in range(8):
        moving.update(_obs_episode([float(i)])[0])
        still.update(_obs_episode([4.0])[0])
        half.update(_obs_episode([i / 2])[0])
    assert moving.values()["observation_stagnation"] == 0.0
    assert still.values()["observation_stagnation"] == 1.0
    assert half.values()["observation_stagnation"] == pytest.approx(0.5)


def test_observation_novelty_subsamples_and_skips_bad_observations() -> None:
    n = MAX_REFERENCE_ROWS + 500
    ep = [ChunkView(np.zeros((1, 1)), np.zeros((1, 1)), observation={"s": np.array([float(i)])}) for i in range(n)]
    params = ObservationNovelty.fit([ep], CFG, observation_keys=["s"], seed=7)
    assert len(params["reference"]) == MAX_REFERENCE_ROWS and params["n_rows"] == n
    assert params == ObservationNovelty.fit([ep], CFG, observation_keys=["s"], seed=7)   # seeded
    fam = ObservationNovelty(CFG, 1, params=params)
    for obs in (None, {}, {"s": np.array([1.0, 2.0])}, {"s": np.array([np.nan])}):
        fam.update(ChunkView(np.zeros((1, 1)), np.zeros((1, 1)), observation=obs))
    assert fam.values() == {"observation_novelty": 0.0, "observation_novelty_mean": 0.0, "observation_stagnation": 0.0}
    with pytest.raises(ValueError, match="observation keys"):
        ObservationNovelty.fit([[ChunkView(np.zeros((1, 1)), np.zeros((1, 1)))]], CFG)
    with pytest.raises(ValueError, match="malformed"):
        ObservationNovelty(CFG, 1, params={**params, "dims": [2]})
    with pytest.raises(ValueError, match="malformed"):
        ObservationNovelty(CFG, 1, params={"keys": ["s"]})


# ------------------------------------------------------------------------------------ dynamics consistency

def test_dynamics_residual_by_hand() -> None:
    # 1-D observation s, 1-D action, K = 1; reference: two transitions, k = 1 (hand-built params)
    params = {"keys": ["s"], "dims": [1], "steps": 1, "k": 1, "window": 3,
              "obs_mean": [0.0], "obs_std": [1.0], "action_mean": [0.0], "action_std": [1.0],
              "displacement_std": [2.0], "features": [[0.0, 0.0], [10.0, 10.0]], "displacements": [[1.0], [3.0]]}
    fam = DynamicsConsistency(CFG, 1, params=params)
    assert fam.observation_keys() == ("s",)
    raws = [np.array([[1.0], [0.0]]), np.array([[9.0], [0.0]]), np.array([[0.0], [0.0]])]
    views = _views(raws, 1, [{"s": np.array([1.0])}, {"s": np.array([4.0])}, {"s": np.array([10.0])}])
    fam.update(views[0])
    assert fam.values() == {"dynamics_residual": 0.0, "dynamics_residual_mean": 0.0}   # no transition yet
    fam.update(views[1])
    # u = (1, 1): nearest (0, 0) -> predicted 1; observed (4 - 1) / 2 = 1.5 -> residual 0.5
    assert fam.values() == {"dynamics_residual": 0.5, "dynamics_residual_mean": 0.5}
    fam.update(views[2])
    # u = (4, 9): nearest (10, 10) (sqrt 37 < sqrt 97) -> predicted 3; observed (10 - 4) / 2 = 3 -> residual 0
    assert fam.values() == {"dynamics_residual": 0.5, "dynamics_residual_mean": 0.25}   # window mean 0.25 < 0.5
    with pytest.raises(ValueError, match="malformed"):
        DynamicsConsistency(CFG, 2, params=params)        # fitted for a 1-D action
    with pytest.raises(ValueError, match="malformed"):
        DynamicsConsistency(CFG, 1, params={k: v for k, v in params.items() if k != "features"})


def _linear_world(gain: float, seed: int, episodes: int, chunks: int = 12, k: int = 3,
                  with_state: bool = True) -> list[list[ChunkView]]:
    """A 2-D point that moves ``gain`` of the way from where it is to each executed target (a robot whose
    controller gain changed answers the same actions differently). The policy leads it along a random
    direction at a random speed, each target ahead of where the point is."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        s = rng.uniform(0, 100, size=2)
        angle, speed = rng.uniform(0, 2 * np.pi), rng.uniform(2, 10)
        v = speed * np.array([np.cos(angle), np.sin(angle)])
        raws, obs = [], []
        for _ in range(chunks):
            obs.append({"pos": s.copy()})
            raw = s + v * np.arange(1, 2 * k + 1)[:, None] + rng.normal(0, 0.5, size=(2 * k, 2))
            raws.append(raw)
            for a in raw[:k]:
                s = s + gain * (a - s)
        out.append(_views(raws, k, obs, state_key="pos" if with_state else None))
    return out


def test_dynamics_residual_separates_a_changed_world() -> None:
    params = DynamicsConsistency.fit(_linear_world(0.5, 0, 200), CFG, observation_keys=["pos"], seed=0)
    assert params["steps"] == 3 and params["n_transitions"] == 200 * 11
    assert params["relative"] is True     # every reference chunk carries the robot's state
    fitted = {"dynamics_consistency": params}
    same = [offline_metrics(ep, CFG, families=["dynamics_consistency"], params=fitted)
            for ep in _linear_world(0.5, 1, 20)]
    other = [offline_metrics(ep, CFG, families=["dynamics_consistency"], params=fitted)
             for ep in _linear_world(0.9, 1, 20)]     # the same seeds: the same policy, a stiffer robot
    for m, floor in (("dynamics_residual_mean", 0.95), ("dynamics_residual", 0.9)):
        hi, lo = [x[m] for x in other], [x[m] for x in same]
        assert auroc(hi, lo) > floor
        assert np.median(hi) > 1.9 * np.median(lo)


# ------------------------------------------------------------------------------------ all three

def _episodes(seed: int, n: int) -> list[list[ChunkView]]:
    return _linear_world(0.5, seed, n, chunks=9, k=3)


def test_fit_json_round_trip_gives_the_same_values() -> None:
    ref = _episodes(10, 15)
    fitted = {cls.name: cls.fit(ref, CFG, observation_keys=["pos"], seed=2) for cls in families(NAMES)}
    assert fitted["chunk_consistency"] is None      # needs no fit
    params = {k: v for k, v in fitted.items() if v is not None}
    back = json.loads(json.dumps(params))
    assert back == params
    for ep in _episodes(11, 3) + _linear_world(0.8, 12, 2, chunks=9, k=3):
        a = offline_metrics(ep, CFG, families=NAMES, params=params)
        b = offline_metrics(ep, CFG, families=NAMES, params=back)
        assert a == b
        assert a["observation_novelty"] > 0 and a["dynamics_residual"] > 0 and a["chunk_consistency_max"] > 0
    assert MonitorSet(CFG, 2, families=NAMES, params=back).observation_keys == ("pos",)


def test_unfitted_families_report_no_evidence() -> None:
    ep = _episodes(20, 1)[0]
    ms = MonitorSet(CFG, 2, backend="numpy", families=NAMES)
    assert ms.observation_keys == ()
    assert ms.values() == NO_EVIDENCE
    for v in ep:
        got = ms.update(v)
    assert {m: got[m] for m in ("observation_novelty", "observation_novelty_mean", "observation_stagnation",
                                "dynamics_residual", "dynamics_residual_mean")} == dict.fromkeys(
        ("observation_novelty", "observation_novelty_mean", "observation_stagnation", "dynamics_residual",
         "dynamics_residual_mean"), 0.0)
    assert got["chunk_consistency_max"] > 0        # needs no fit


def test_streaming_equals_offline() -> None:
    ref = _episodes(30, 10)
    params = {cls.name: p for cls in families(NAMES)
              if (p := cls.fit(ref, CFG, observation_keys=["pos"])) is not None}
    for ep in _episodes(31, 2) + _linear_world(1.0, 32, 2, chunks=9, k=3):
        streamed = _stream(ep, params)[-1]
        # offline fills the previous chunk in from the order itself
        bare = [v._replace(previous_raw=None, previous_executed=0) for v in ep]
        assert streamed == offline_metrics(bare, CFG, families=NAMES, params=params)
        # params from the contract's metadata, as a stored contract carries them
        contract = Contract.box([-1e6, -1e6], [1e6, 1e6], metadata={"monitor_params": params})
        guard = SafetyGuard(contract, "monitor", executed_steps=3, monitor_families=NAMES, backend="numpy")
        assert guard.observation_keys == ("pos",)
        for v in ep:
            _, report = guard.step(v.raw, current_state=v.state, observation=v.observation)
        assert {m: report.monitors[m] for m in streamed} == streamed


def test_needs() -> None:
    assert ChunkConsistency.needs == {"chunks", "tail"}
    assert ObservationNovelty.needs == {"observation"}
    assert DynamicsConsistency.needs == {"observation", "chunks"}
    have = families_for(("chunks", "tail"))
    assert "chunk_consistency" in have and "observation_novelty" not in have and "dynamics_consistency" not in have
    assert "dynamics_consistency" in families_for(("chunks", "observation"))


def test_a_hold_or_an_invalid_chunk_breaks_the_chunk_chain() -> None:
    # A self-consistent plan (x = t) never disagrees with itself; held steps or a NaN chunk between two chunks
    # shift what the next chunk plans against the last valid one: it must not be compared with it.
    plan = np.stack([np.arange(100.0), np.zeros(100)], axis=1)
    for interruption in (None, "hold", "nan"):
        guard = SafetyGuard(None, "monitor", executed_steps=2, monitor_families=["chunk_consistency"])
        t = 0
        for c in range(5):
            if c == 2 and interruption == "hold":
                guard.hold()
                t += 2
            elif c == 2 and interruption == "nan":
                bad = plan[t:t + 4].copy()
                bad[0, 0] = np.nan
                guard.step(bad)
                t += 2
            _, report = guard.step(plan[t:t + 4].copy())
            t += 2
        assert report.monitors["chunk_consistency_max"] == 0.0, interruption
        assert report.monitors["chunk_consistency_mean"] == 0.0, interruption


def test_stagnation_windows_never_span_a_missing_observation() -> None:
    # fit pairs chunk c with c + P by index and skips pairs with a gap; streaming must count the same way
    params = ObservationNovelty.fit([_obs_episode(list(np.arange(40.0)))], CFG, observation_keys=["s"])
    values = []
    for xs in ([i * 0.5 for i in range(24)], [None if i % 4 == 3 else i * 0.5 for i in range(24)]):
        fam = ObservationNovelty(CFG, 1, params=params)
        for x in xs:
            fam.update(ChunkView(np.zeros((1, 1)), np.zeros((2, 1)),
                                 observation=None if x is None else {"s": np.array([x])}))
        values.append(fam.values()["observation_stagnation"])
    assert values[0] == pytest.approx(0.5) and values[1] == pytest.approx(0.5)


def test_monitor_traces_carry_the_observation_and_the_params() -> None:
    from safecontract.proxy.alarm.policy_calibration import monitor_traces

    ref = _episodes(40, 10)
    params = {cls.name: p for cls in families(NAMES)
              if (p := cls.fit(ref, CFG, observation_keys=["pos"])) is not None}
    ep = [v._replace(previous_raw=None, previous_executed=0) for v in _linear_world(0.9, 41, 1, chunks=9, k=3)[0]]
    trace = monitor_traces(ep, CFG, families=NAMES, success=False, params=params)
    last = {m: float(v[-1]) for m, v in trace.values.items()}
    assert last == offline_metrics(ep, CFG, families=NAMES, params=params)
    assert last["dynamics_residual"] > 0 and last["observation_novelty"] > 0
