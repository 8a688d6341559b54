"""Monitor selection: the paper's Table I reproduced from its own data, raw-action bodies, validation."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safecontract.proxy.monitors.base import FAMILIES, families
from safecontract.proxy.selection.ranking import format_ranking_table, select_monitors

DATA = Path(__file__).resolve().parents[1] / "data" / "paper_table1"

# Table I of the founding paper (data/paper_table1/README.md): AUROC to two decimals and bootstrap CIs.
PAPER_TABLE = {
    "diffusion_pusht": {"reversal_rate": (0.79, (0.69, 0.88)), "jerk_mean": (0.41, (0.30, 0.54)),
                        "momentum_coherence": (0.70, None), "spectral_energy": (0.34, None),
                        "total_variation": (0.71, None), "velocity_violations": (0.41, None),
                        "stall_rate": (0.50, None)},
    "vqbet_pusht": {"reversal_rate": (0.93, (0.88, 0.97)), "jerk_mean": (0.88, (0.81, 0.94)),
                    "momentum_coherence": (0.86, None), "spectral_energy": (0.75, None),
                    "total_variation": (0.89, None), "velocity_violations": (0.69, None),
                    "stall_rate": (0.49, None), "jerk_violations": (0.89, None)},
    "act_aloha": {"reversal_rate": (0.91, (0.79, 0.99)), "jerk_mean": (0.69, (0.54, 0.84)),
                  "momentum_coherence": (0.71, None), "spectral_energy": (0.74, None),
                  "total_variation": (0.75, None), "velocity_violations": (0.52, None),
                  "stall_rate": (0.53, None)},
}


@pytest.fixture(scope="module")
def paper_results() -> dict[str, dict]:
    return {name: select_monitors(json.loads((DATA / f"{name}.json").read_text())) for name in PAPER_TABLE}


@pytest.mark.parametrize("policy", sorted(PAPER_TABLE))
def test_reproduces_paper_table1(paper_results: dict[str, dict], policy: str) -> None:
    res = paper_results[policy]
    for metric, (paper_auc, paper_ci) in PAPER_TABLE[policy].items():
        m = res["monitors"][metric]
        assert round(m["auroc"], 2) == pytest.approx(paper_auc, abs=1e-9), (metric, m["auroc"])
        if paper_ci is not None:
            assert m["ci95"][0] == pytest.approx(paper_ci[0], abs=0.02), (metric, m["ci95"])
            assert m["ci95"][1] == pytest.approx(paper_ci[1], abs=0.02), (metric, m["ci95"])
    assert any(w.startswith("LENGTH CONFOUND") for w in res["warnings"])
    assert res["baselines"]["episode_length"]["auroc"] >= 0.99
    assert res["ranking"][0] == "reversal_rate"            # the paper's best monitor for every policy
    assert "reversal_rate" in res["recommended"]["primary"]
    assert "stall_rate" in res["recommended"]["avoid"]
    json.dumps(res, allow_nan=False)                       # JSON-safe for the REST layer


@pytest.mark.parametrize("policy", sorted(PAPER_TABLE))
def test_pooled_bootstrap_also_within_paper_cis(policy: str) -> None:
    # The paper's bootstrap scheme is unknown; resampling within class (default) and pooled both match.
    body = json.loads((DATA / f"{policy}.json").read_text())
    body["bootstrap"] = {"resamples": 2000, "seed": 3, "scheme": "pooled"}
    res = select_monitors(body)
    for metric, (_, paper_ci) in PAPER_TABLE[policy].items():
        if paper_ci is not None:
            assert res["monitors"][metric]["ci95"] == pytest.approx(list(paper_ci), abs=0.02), metric


def test_paper_counts_and_published_p_value(paper_results: dict[str, dict]) -> None:
    assert (paper_results["diffusion_pusht"]["n_success"], paper_results["diffusion_pusht"]["n_failure"]) == (61, 39)
    assert (paper_results["act_aloha"]["n_success"], paper_results["act_aloha"]["n_failure"]) == (24, 26)
    # architecture.md's example: VQ-BeT reversal rate p = 4.7e-14 (one-sided Mann–Whitney).
    assert paper_results["vqbet_pusht"]["monitors"]["reversal_rate"]["p_value"] == pytest.approx(4.7e-14, rel=0.01)
    # Below-chance monitors are reported below 0.5, not flipped, and avoided.
    spec = paper_results["diffusion_pusht"]["monitors"]["spectral_energy"]
    assert spec["auroc"] < 0.5 and "spectral_energy" in paper_results["diffusion_pusht"]["recommended"]["avoid"]


def _episode(rng: np.random.Generator, fail: bool, t: int | None = None) -> dict:
    """Synthetic 2-D episode: failures chatter (sign-flipping noise on a ramp), successes are smooth."""
    t = t or int(rng.integers(150, 250))
    ramp = np.linspace(0, 50, t)[:, None] * np.array([1.0, 0.5]) + 200
    noise = rng.normal(size=(t, 2)) * (3.0 if fail else 0.05)
    return {"success": not fail, "actions": (ramp + noise).tolist()}


def test_raw_actions_body_ranks_the_chatter_monitors() -> None:
    rng = np.random.default_rng(0)
    body = {"episodes": [_episode(rng, i % 2 == 0, t=200) for i in range(20)],
            "config": {"task": "pusht"}, "bootstrap": {"resamples": 500, "seed": 1}}
    res = select_monitors(body)
    assert (res["n_success"], res["n_failure"]) == (10, 10)
    assert "reversal_fraction" in res["monitors"] and "spectral_energy_nodc" in res["monitors"]
    assert res["monitors"]["reversal_fraction"]["auroc"] == 1.0
    assert res["monitors"]["jerk_rms"]["auroc"] == 1.0
    assert "reversal_fraction" in res["recommended"]["primary"]
    # All episodes have the same length: the length baseline is constant, so no confound warning.
    assert res["baselines"]["episode_length"]["auroc"] == 0.5
    assert not any(w.startswith("LENGTH CONFOUND") for w in res["warnings"])
    assert res["settings"]["bootstrap"] == {"resamples": 500, "seed": 1, "scheme": "stratified"}
    roles = res["recommended"]
    assert sorted(roles["primary"] + roles["secondary"] + roles["avoid"]) == sorted(res["ranking"])
    assert select_monitors(copy.deepcopy(body)) == res    # deterministic (seeded)


def _metric_body(n: int = 8) -> dict:
    rng = np.random.default_rng(4)
    eps = []
    for i in range(2 * n):
        fail = i < n
        eps.append({"success": not fail,
                    "metrics": {"good": float(rng.normal(2 if fail else 0)), "flat": 1.0,
                                "episode_length": 300 if fail else int(rng.integers(100, 299))}})
    return {"episodes": eps, "bootstrap": {"resamples": 300, "seed": 0}}


def test_precomputed_metrics_warnings() -> None:
    body = _metric_body()
    body["episodes"][0]["metrics"]["good"] = None           # one missing value
    body["episodes"][1]["metrics"]["sparse"] = 1.0          # present in one episode only
    res = select_monitors(body)
    assert res["monitors"]["good"]["n"] == 15
    assert "sparse" in res["excluded"]
    text = " | ".join(res["warnings"])
    assert "'good' is missing" in text and "'flat' is constant" in text and "LENGTH CONFOUND" in text
    assert res["monitors"]["flat"]["auroc"] == 0.5 and "flat" in res["recommended"]["avoid"]


def test_length_warning_absent_without_length_but_says_so() -> None:
    body = _metric_body()
    for e in body["episodes"]:
        del e["metrics"]["episode_length"]
    res = select_monitors(body)
    assert any("episode_length not available" in w for w in res["warnings"])


def test_format_ranking_table(paper_results: dict[str, dict]) -> None:
    text = format_ranking_table(paper_results["vqbet_pusht"])
    lines = text.splitlines()
    assert lines[0] == "episodes: 48 success, 52 failure"
    assert lines[1].split() == ["rank", "monitor", "AUROC", "95%", "CI", "p", "p_holm", "n", "use"]
    assert "0.933" in lines[3] and "reversal_rate" in lines[3] and "primary" in lines[3]
    assert any(line.startswith("-") and "episode_length" in line for line in lines)
    assert any(line.startswith("WARNING: LENGTH CONFOUND") for line in lines)
    table = [line for line in lines[1:] if not line.startswith("WARNING")]
    col = lines[1].index("AUROC") + len("AUROC")           # numbers right-aligned under their header
    assert all(line[col - 1].isdigit() for line in table[2:])


@pytest.mark.parametrize("mutate, message", [
    (lambda b: b.pop("episodes"), "episodes"),
    (lambda b: b.update(extra=1), "unknown body keys"),
    (lambda b: b["episodes"][0].update(success=1), "success"),
    (lambda b: b["episodes"][0].pop("metrics"), "needs 'actions' or 'metrics'"),
    (lambda b: b["episodes"][0]["metrics"].update(good="x"), "must be a number"),
    (lambda b: b.update(episodes=b["episodes"][:12]), "at least 5"),
    (lambda b: b.update(bootstrap={"resamples": 5}), "resamples"),
    (lambda b: b.update(bootstrap={"seed": -1}), "seed"),
    (lambda b: b.update(bootstrap={"scheme": "bca"}), "scheme"),
    (lambda b: b.update(bootstrap={"n": 1}), "unknown keys"),
    (lambda b: b.update(alpha=1.5), "alpha"),
    (lambda b: b.update(config={"task": "mars"}), "unknown task"),
    (lambda b: b["episodes"][0].update(actions=[[1.0, 2.0], [1.0]]), "different lengths"),
    (lambda b: b["episodes"][0].update(actions=[[1.0, "a"]]), "only numbers"),
    (lambda b: b["episodes"][0].update(actions=[[1.0, 2.0]], metrics={"episode_length": 1}), "both computed"),
    (lambda b: b["episodes"][0].update(bogus=True), "unknown keys"),
])
def test_invalid_bodies_raise_value_error(mutate, message: str) -> None:
    body = _metric_body()
    mutate(body)
    with pytest.raises(ValueError, match=message):
        select_monitors(body)


def test_mixed_action_dims_rejected() -> None:
    rng = np.random.default_rng(1)
    eps = [_episode(rng, i % 2 == 0, t=40) for i in range(10)]
    eps[3]["actions"] = [row + [0.0] for row in eps[3]["actions"]]
    with pytest.raises(ValueError, match="joint counts"):
        select_monitors({"episodes": eps, "bootstrap": {"resamples": 100}})
    with pytest.raises(ValueError):
        select_monitors([])  # type: ignore[arg-type]


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-10, 10) | st.floats(allow_nan=True) | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["success", "actions", "metrics", "config", "bootstrap", "resamples", "seed",
                         "task", "max_delta", "stall_window", "alpha", "x"]), inner, max_size=4),
    max_leaves=12)


@settings(max_examples=200, deadline=None)
@given(garbage=_json, where=st.sampled_from(["episodes", "config", "bootstrap", "alpha", "actions", "metrics",
                                             "success"]))
def test_arbitrary_json_only_ever_raises_value_error(garbage, where: str) -> None:
    # Whatever a client posts, the REST layer must only ever see ValueError (-> 422), never a crash.
    body = _metric_body()
    if where in ("actions", "metrics", "success"):
        body["episodes"][3][where] = garbage
    else:
        body[where] = garbage
    try:
        res = select_monitors(body)
    except ValueError:
        return
    json.dumps(res, allow_nan=False)      # a body that is accepted still gives a JSON-safe answer


# ------------------------------------------------------------------------------------------- chunk records
def _as_chunks(ep: dict, k: int, tails: bool) -> dict:
    """An actions episode as chunk records: K executed steps per chunk (+ a 3-step tail when ``tails``)."""
    a = np.asarray(ep["actions"])
    chunks, executed = [], []
    for s in range(0, a.shape[0], k):
        raw = a[s:s + k]
        if tails:
            raw = np.vstack((raw, raw[-1:] + np.arange(1, 4)[:, None]))
        chunks.append(raw.tolist())
        executed.append(min(k, a.shape[0] - s))
    out = {"success": ep["success"], "chunks": chunks}
    if tails:
        out["executed"] = executed
        out["states"] = [c[0] for c in chunks]
        out["received_at"] = [0.1 * i for i in range(len(chunks))]
    return out


@pytest.mark.parametrize("tails", [False, True])
def test_chunk_records_give_the_executed_stream_the_same_metrics(tails: bool) -> None:
    rng = np.random.default_rng(2)
    actions = {"episodes": [_episode(rng, i % 2 == 0, t=int(rng.integers(60, 90))) for i in range(12)],
               "config": {"task": "pusht"}, "bootstrap": {"resamples": 200, "seed": 0}}
    chunked = copy.deepcopy(actions)
    chunked["episodes"] = [_as_chunks(ep, 8, tails) for ep in actions["episodes"]]
    by_actions, by_chunks = select_monitors(actions), select_monitors(chunked)
    families()   # (the registry loads the built-in families on first use)
    # the tails never reach the executed stream: its metrics, their statistics and their order are the same;
    # the chunk records add only the families that read chunks (with tails: chunk consistency)
    def own(entry: dict) -> dict:   # Holm's adjusted p-value depends on how many monitors are tested
        return {k: v for k, v in entry.items() if k != "p_holm"}

    assert {m: own(by_chunks["monitors"][m]) for m in by_actions["monitors"]} == {
        m: own(e) for m, e in by_actions["monitors"].items()}
    assert all(by_chunks["monitors"][m]["p_holm"] >= e["p_holm"] for m, e in by_actions["monitors"].items())
    assert [m for m in by_chunks["ranking"] if m in by_actions["monitors"]] == by_actions["ranking"]
    added = set(by_chunks["monitors"]) - set(by_actions["monitors"])
    assert added == (set(FAMILIES["chunk_consistency"].metrics) if tails else set())


def _chunk_body() -> dict:
    rng = np.random.default_rng(3)
    return {"episodes": [_as_chunks(_episode(rng, i % 2 == 0, t=40), 8, True) for i in range(10)],
            "bootstrap": {"resamples": 100}}


@pytest.mark.parametrize("mutate, message", [
    (lambda e: e.update(actions=[[1.0, 2.0]]), "cannot come with chunk records"),
    (lambda e: e.pop("chunks"), "describe 'chunks'"),
    (lambda e: e.update(chunks=[]), "non-empty list of chunks"),
    (lambda e: e["chunks"][1].append([1.0]), "different lengths"),
    (lambda e: e["chunks"][1].__setitem__(0, [1.0, 2.0, 3.0]), "different lengths"),
    (lambda e: e["chunks"].__setitem__(1, [[1.0, 2.0, 3.0]] * 3), "different joint counts"),
    (lambda e: e["chunks"][0].__setitem__(0, [float("nan"), 1.0]), "NaN or Inf"),
    (lambda e: e["chunks"][0].__setitem__(0, [10 ** 400, 1.0]), "too large"),
    (lambda e: e["executed"].__setitem__(0, 99), r"executed\[0\] must be an integer in \[1, H\]"),
    (lambda e: e["executed"].__setitem__(0, 0), "executed"),
    (lambda e: e["executed"].__setitem__(0, True), "executed"),
    (lambda e: e["executed"].pop(), "one entry per chunk"),
    (lambda e: e["states"].pop(), "one entry per chunk"),
    (lambda e: e["states"].__setitem__(1, [1.0]), "states have different lengths"),
    (lambda e: e["states"].__setitem__(1, ["a"]), "only numbers"),
    (lambda e: e["received_at"].__setitem__(1, None), "only numbers"),
])
def test_invalid_chunk_records_raise_value_error(mutate, message: str) -> None:
    body = _chunk_body()
    mutate(body["episodes"][0])
    with pytest.raises(ValueError, match=message):
        select_monitors(body)


def test_a_chunk_without_a_state_is_null() -> None:
    body = _chunk_body()
    body["episodes"][0]["states"][2] = None
    res = select_monitors(body)
    assert res["n_success"] == res["n_failure"] == 5


@settings(max_examples=80, deadline=None)
@given(garbage=_json, where=st.sampled_from(["chunks", "executed", "states", "received_at"]))
def test_arbitrary_chunk_records_only_ever_raise_value_error(garbage, where: str) -> None:
    body = _chunk_body()
    body["episodes"][3][where] = garbage
    try:
        res = select_monitors(body)
    except ValueError:
        return
    json.dumps(res, allow_nan=False)


def test_the_body_schema_accepts_every_body_select_accepts() -> None:
    # The REST API publishes BODY_SCHEMA as its requestBody: it must describe what select accepts.
    from jsonschema import Draft202012Validator

    from safecontract.proxy.selection.schema import BODY_SCHEMA

    Draft202012Validator.check_schema(BODY_SCHEMA)
    validator = Draft202012Validator(BODY_SCHEMA)
    rng = np.random.default_rng(0)
    for path in sorted(DATA.glob("*.json")):   # (test_reproduces_paper_table1 runs select on them)
        validator.validate(json.loads(path.read_text()))
    for body in (_chunk_body(), _metric_body(),
                 {"episodes": [_episode(rng, i % 2 == 0, t=40) for i in range(10)], "config": {"task": "pusht"},
                  "alpha": 0.1, "bootstrap": {"resamples": 100, "seed": 2, "scheme": "pooled"}}):
        select_monitors(body)
        validator.validate(body)
    assert not validator.is_valid({"episodes": [{"success": True, "bogus": 1}]})
    assert not validator.is_valid({"episodes": [{"success": True, "executed": [0]}]})


def test_run_folder_episodes_go_as_chunk_records_without_tails() -> None:
    from safecontract.clients.runfolder import select_episode

    raw = np.arange(20.0).reshape(10, 2)
    starts = np.arange(10) % 4 == 0
    ep = select_episode({"raw_actions": raw, "chunk_start": starts}, True)
    assert ep == {"success": True, "chunks": [raw[0:4].tolist(), raw[4:8].tolist(), raw[8:].tolist()]}
    assert select_episode({"raw_actions": raw, "chunk_start": starts}, False, prefix=6)["chunks"] == [
        raw[0:4].tolist(), raw[4:6].tolist()]
    assert select_episode({"raw_actions": raw}, True) == {"success": True, "actions": raw.tolist()}  # older folders
    assert select_episode({"raw_actions": np.empty((0, 2)), "chunk_start": np.empty(0, bool)}, True) is None
