"""Sample dispersion (issue 25): the family's math, and N samples per observation through a real proxy.

The service tests run the real uvicorn proxy (``ProxyServer``) in front of the project's policy server
(``PolicyServerThread``) on loopback ports, with openpi-client as the robot.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.monitors.base import ChunkView, offline_metrics
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.monitors.sample_dispersion import (
    SampleDispersion,
    dispersion_scale,
    sample_entropy,
    sample_mmd,
)
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.contract_source import load_guard
from safecontract.proxy.service.samples import derived_seed
from safecontract.proxy.service.server import ProxyServer
from safecontract.sim_server.policies import make_policy
from safecontract.sim_server.policy_server import PolicyServerThread

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

NOISY = "pusht-expert+noise:sigma=10"


# ------------------------------------------------------------------------------------------- the math


def direct_entropy(samples: np.ndarray, scale: np.ndarray) -> float:
    """FIPER-style binned entropy, written out: per step and joint, np.unique bin counts."""
    keep = [s for s in samples if np.isfinite(s).all()]
    x = np.stack(keep)
    n = len(keep)
    vals = []
    for h in range(x.shape[1]):
        for d in range(x.shape[2]):
            _, counts = np.unique(np.floor(x[:, h, d] / scale[d]), return_counts=True)
            p = counts / n
            vals.append(-(p * np.log(p)).sum() / np.log(n))
    return float(np.mean(vals))


def direct_mmd(prev: np.ndarray, k: int, cur: np.ndarray, scale: np.ndarray) -> float:
    """Biased MMD² with the Gaussian kernel of the module docstring, as a double loop."""
    length = min(prev.shape[1] - k, cur.shape[1])
    xs = [p[k:k + length] / scale for p in prev if np.isfinite(p).all()]
    ys = [c[:length] / scale for c in cur if np.isfinite(c).all()]

    def kern(a: np.ndarray, b: np.ndarray) -> float:
        return math.exp(-float(((a - b) ** 2).sum()) / (2 * length))

    kxx = np.mean([kern(a, b) for a in xs for b in xs])
    kyy = np.mean([kern(a, b) for a in ys for b in ys])
    kxy = np.mean([kern(a, b) for a in xs for b in ys])
    return float(kxx + kyy - 2 * kxy)


def test_entropy_and_mmd_match_a_direct_computation() -> None:
    rng = np.random.default_rng(7)
    scale = np.array([2.0, 0.5])
    for n in (3, 4, 8):
        prev = rng.normal(0, 3, size=(n, 8, 2))
        cur = rng.normal(0.5, 2, size=(n, 8, 2))
        cur[1] = np.nan   # a missing sample is left out of both statistics
        assert sample_entropy(cur, scale) == pytest.approx(direct_entropy(cur, scale), rel=1e-12)
        assert sample_mmd(prev, 4, cur, scale) == pytest.approx(direct_mmd(prev, 4, cur, scale), rel=1e-9, abs=1e-12)
    same = np.repeat(rng.normal(size=(1, 8, 2)), 4, axis=0)
    assert sample_entropy(same, scale) == 0.0                      # one bin: no dispersion
    kept_plan = np.concatenate((same[:, 4:], same[:, :4] + 100.0), axis=1)   # rows 0..3 = the previous rows 4..7
    assert sample_mmd(same, 4, kept_plan, scale) == pytest.approx(0.0, abs=1e-12)
    distinct = np.arange(4, dtype=float)[:, None, None] * 10 * np.ones((4, 8, 2))
    assert sample_entropy(distinct, scale) == pytest.approx(1.0)   # every sample in a bin of its own
    assert math.isnan(sample_entropy(np.full((4, 8, 2), np.nan), scale))   # nothing received
    assert math.isnan(sample_mmd(prev, 8, cur, scale))             # no overlap (executed to its end)


def test_the_scale_is_the_velocity_limit_else_the_stall_threshold() -> None:
    cfg = MonitorConfig(max_delta=(3.0, math.inf), stall_threshold=0.25)
    np.testing.assert_array_equal(dispersion_scale(cfg, 2), [3.0, 0.25])
    np.testing.assert_array_equal(dispersion_scale(MonitorConfig(stall_threshold=0.0), 3), [1.0, 1.0, 1.0])


def test_the_family_streams_as_offline_and_is_idle_without_samples() -> None:
    rng = np.random.default_rng(3)
    contract = Contract.box(lower=-50.0, upper=50.0, max_delta=2.0, dim=2, name="b")
    guard = SafetyGuard(contract, "monitor", executed_steps=4, samples=4)
    views = []
    for c in range(6):
        samples = rng.normal(c, 1.0 + c, size=(4, 8, 2))
        _, report = guard.step(samples[0], samples=samples)
        views.append(ChunkView(samples[0, :4], samples[0], step_start=4 * c, chunk_index=c, samples=samples))
    streamed = {k: v for k, v in report.monitors.items() if k.startswith("sample_dispersion")}
    offline = offline_metrics(views, MonitorConfig.for_contract(contract), families=["sample_dispersion"])
    assert streamed == pytest.approx(offline, rel=1e-12)
    assert streamed["sample_dispersion_mmd_max"] > 0 and streamed["sample_dispersion_entropy_max"] > 0
    # N = 1: the family is not live in the guard (costs nothing) and reports its no-evidence values
    off = SafetyGuard(contract, "monitor", executed_steps=4)
    _, rep = off.step(np.zeros((8, 2)))
    assert all(rep.monitors[m] == 0.0 for m in SampleDispersion.metrics)
    assert not any(isinstance(m, SampleDispersion) for m in off._monitors._live)
    assert any(isinstance(m, SampleDispersion) for m in guard._monitors._live)


def test_derived_seeds_differ_per_connection_and_are_reproducible() -> None:
    seeds = [derived_seed(3, i) for i in range(1, 16)]
    assert len(set(seeds)) == 15 and 3 not in seeds and all(0 <= s < 2**31 for s in seeds)
    assert seeds == [derived_seed(3, i) for i in range(1, 16)]


# ------------------------------------------------------------------------------------------- bad values


@pytest.mark.parametrize("bad", [0, 17, -1, True, 2.0, "4"])
def test_bad_sample_counts_are_refused_with_a_clear_error(bad, tmp_path) -> None:
    with pytest.raises(ValueError, match=r"--samples must be an integer in 1\.\.16"):
        ProxyConfig(upstream="ws://127.0.0.1:1", samples=bad)
    contract = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=2, name="b")
    body = contract.to_dict()
    body["metadata"] = {**body.get("metadata", {}), "samples": bad}
    with pytest.raises(ValueError, match=r"contract metadata\.samples must be an integer in 1\.\.16"):
        load_guard(body, mode="clip", exec_steps=None)
    with pytest.raises(ValueError, match="samples-wait"):
        ProxyConfig(upstream="ws://127.0.0.1:1", samples=4, samples_wait=-0.1)


def test_the_cli_refuses_a_bad_sample_count(capsys) -> None:
    from safecontract.cli import main

    assert main(["proxy", "--upstream", "ws://127.0.0.1:1", "--samples", "17"]) == 2
    assert "--samples must be an integer in 1..16" in capsys.readouterr().err


def test_the_rest_api_refuses_a_contract_with_a_bad_sample_count(tmp_path) -> None:
    token = "test-token-0123456789"
    body = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=2, name="b").to_dict()
    cfg = ProxyConfig(upstream="ws://127.0.0.1:9", port=0, token=token, db_path=tmp_path / "p.db", log_level="warning")
    with ProxyServer(cfg) as srv:
        auth = {"Authorization": f"Bearer {token}"}
        r = httpx.put(f"{srv.http_url}/v1/contracts/b", headers=auth,
                      json={**body, "metadata": {**body.get("metadata", {}), "samples": 99}})
        assert r.status_code == 422 and "metadata.samples must be an integer in 1..16" in r.text
        r = httpx.put(f"{srv.http_url}/v1/contracts/b", headers=auth,
                      json={**body, "metadata": {**body.get("metadata", {}), "samples": 8}})
        assert r.status_code in (200, 201)


def test_a_contract_names_its_own_sample_count() -> None:
    contract = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=2, name="b")
    body = contract.to_dict()
    body["metadata"] = {**body.get("metadata", {}), "samples": 8}
    _, guard = load_guard(body, mode="clip", exec_steps=None, samples=2)
    assert guard.samples == 8          # the contract's wins over the proxy's --samples
    _, guard = load_guard(contract, mode="clip", exec_steps=None, samples=2)
    assert guard.samples == 2


# ------------------------------------------------------------------------------------------- through the proxy


class Counting:
    """A policy factory for PolicyServer: counts the instances (= upstream connections) it made."""

    def __init__(self, spec: str, wrap=None) -> None:
        self.spec = spec
        self.wrap = wrap
        self.made = 0
        self._lock = threading.Lock()

    def __call__(self):
        with self._lock:
            self.made += 1
            index = self.made
        policy = make_policy(self.spec)
        return policy if self.wrap is None else self.wrap(policy, index)


@contextlib.contextmanager
def stack(factory, tmp_path: Path, **cfg) -> Iterator[tuple[PolicyServerThread, ProxyServer]]:
    contract = Contract.box(lower=0.0, upper=512.0, max_delta=20.0, dim=2, name="pusht-box")
    cfile = tmp_path / "pusht-box.json"
    contract.to_json(cfile)
    with PolicyServerThread(factory) as pol:
        config = ProxyConfig(upstream=pol.url, port=0, contract=str(cfile), db_path=tmp_path / f"p{time.time_ns()}.db",
                             exec_steps=4, upstream_timeout=5.0, first_upstream_timeout=10.0, log_level="warning",
                             **cfg)
        with ProxyServer(config) as srv:
            yield pol, srv


def pusht_observations(seed: int, n: int) -> list[dict]:
    """n PushT observations of one episode (the expert's own, stepped 4 times between requests)."""
    from safecontract.clients.tasks import make_task

    task = make_task("pusht")
    expert = make_policy("pusht-expert")
    obs = dict(task.reset(seed))
    expert.reset(seed)
    out = []
    for _ in range(n):
        out.append(dict(obs))
        for a in expert.infer(obs)[:4]:
            obs, _done, _info = task.step(a)
            obs = dict(obs)
    task.close()
    out[0] = {**out[0], "reset": True, "seed": seed}
    return out


def episode(srv: ProxyServer, observations: list[dict]) -> tuple[dict, list[dict]]:
    robot = WebsocketClientPolicy(srv.ws_url)
    try:
        meta = robot.get_server_metadata()
        return meta, [robot.infer(o) for o in observations]
    finally:
        robot._ws.close()


@pytest.fixture(scope="module")
def observations() -> list[dict]:
    return pusht_observations(5, 4)


def test_a_stochastic_policy_at_four_samples_gives_the_robot_its_one_sample_chunk(tmp_path, observations) -> None:
    one, four = Counting(NOISY), Counting(NOISY)
    with stack(one, tmp_path) as (_, srv):
        meta1, answers1 = episode(srv, observations)
    with stack(four, tmp_path, samples=4, samples_wait=2.0) as (_, srv):
        meta4, answers4 = episode(srv, observations)
        sid = meta4["safety"]["session_id"]
        detail = httpx.get(f"{srv.http_url}/v1/sessions/{sid}").json()
        metrics = httpx.get(f"{srv.http_url}/metrics").text
    assert one.made == 1, "samples = 1 opens no extra upstream connection"
    assert four.made == 4, "samples = 4: three extra connections for the one robot"
    assert meta1["safety"]["samples"] == 1 and meta4["safety"]["samples"] == 4
    for a1, a4 in zip(answers1, answers4, strict=True):
        # exactly what the robot got with one sample: the first connection's chunk, enforced as then
        np.testing.assert_array_equal(a4["actions"], a1["actions"])
        np.testing.assert_array_equal(a4["safety"]["raw_actions"], a1["safety"]["raw_actions"])
        assert a4["actions"].shape == a1["actions"].shape == (8, 2)
        assert a4["safety"]["modified_steps"] == a1["safety"]["modified_steps"]
        assert "samples" not in a1["safety"] and "sample_actions" not in a1["safety"]
        cost = a4["safety"]["samples"]
        assert cost["n"] == 4 and cost["received"] == 4 and cost["missing"] == 0 and cost["extra_inferences"] == 3
        assert 0 <= cost["extra_wait_ms"] < 2000
        assert 0 < cost["sample_dispersion_entropy"] <= 1
        sample_actions = a4["safety"]["sample_actions"]                        # (H, N, D)
        assert sample_actions.shape == (8, 4, 2)
        np.testing.assert_array_equal(sample_actions[:, 0], a4["safety"]["raw_actions"])
        assert np.ptp(sample_actions, axis=1).max() > 1.0                      # the samples differ
    mmds = [a["safety"]["samples"]["sample_dispersion_mmd"] for a in answers4]
    assert math.isnan(mmds[0]) and all(math.isfinite(m) and m > 0 for m in mmds[1:])
    # the monitors (one chunk late in the response) and the session's totals
    assert answers4[-1]["safety"]["monitors"]["sample_dispersion_entropy_max"] > 0
    assert detail["samples"]["extra_inferences"] == 3 * len(observations) and detail["samples"]["failed"] == 0
    assert "safecontract_sample_extra_inferences_total 12.0" in metrics


def test_the_deterministic_expert_has_no_dispersion(tmp_path, observations) -> None:
    with stack(Counting("pusht-expert"), tmp_path, samples=4, samples_wait=2.0) as (_, srv):
        _, answers = episode(srv, observations)
    for a in answers:
        cost = a["safety"]["samples"]
        assert cost["received"] == 4 and cost["sample_dispersion_entropy"] == 0.0
        sa = a["safety"]["sample_actions"]
        assert np.ptp(sa, axis=1).max() == 0.0
    assert all(a["safety"]["samples"]["sample_dispersion_mmd"] < 1e-3 for a in answers[1:])


class FailsLater:
    """Wraps a policy: the instances after the first (the extra connections) raise on their 2nd request, so
    the policy server answers an error frame and closes the connection."""

    def __init__(self, policy, index: int) -> None:
        self.policy, self.index, self.metadata, self.calls = policy, index, policy.metadata, 0

    def reset(self, seed=None) -> None:
        self.policy.reset(seed)

    def infer(self, obs):
        self.calls += 1
        if self.index in (2, 3) and self.calls == 2:
            raise RuntimeError("extra connection dies")
        return self.policy.infer(obs)


def test_a_dying_extra_connection_never_breaks_the_robot_session(tmp_path, observations) -> None:
    factory = Counting(NOISY, FailsLater)
    with stack(factory, tmp_path, samples=4, samples_wait=2.0) as (_, srv):
        meta, answers = episode(srv, observations)
        detail = httpx.get(f"{srv.http_url}/v1/sessions/{meta['safety']['session_id']}").json()
    assert [a["safety"]["held"] for a in answers] == [False] * len(answers)
    assert all("fault" not in a["safety"] for a in answers) and detail["faulted"] is False
    costs = [a["safety"]["samples"] for a in answers]
    assert costs[0]["received"] == 4 and costs[1]["failed"] == 2 and costs[1]["received"] == 2
    assert costs[2]["received"] == 4, "the failed connections are reopened on the next request"
    assert detail["samples"]["failed"] == 2 and detail["samples"]["connections_opened"] == 5
    assert factory.made == 6    # the robot's + 3 extra + 2 reopened


class SlowExtras:
    """Instances after the first take 0.6 s per chunk: their samples are late."""

    def __init__(self, policy, index: int) -> None:
        self.policy, self.index, self.metadata = policy, index, policy.metadata

    def reset(self, seed=None) -> None:
        self.policy.reset(seed)

    def infer(self, obs):
        if self.index > 1:
            time.sleep(0.6)
        return self.policy.infer(obs)


def test_late_samples_are_missing_and_the_robot_waits_at_most_the_bound(tmp_path, observations) -> None:
    with stack(Counting(NOISY, SlowExtras), tmp_path, samples=3, samples_wait=0.05) as (_, srv):
        _, answers = episode(srv, observations[:2])
    first, second = (a["safety"]["samples"] for a in answers)
    assert first["late"] == 2 and first["received"] == 1 and first["missing"] == 2
    assert 40 <= first["extra_wait_ms"] < 300
    assert math.isnan(first["sample_dispersion_entropy"])        # one sample only: no dispersion
    # the late exchanges still run: the next request finds those connections busy and skips them
    assert second["busy"] + second["late"] == 2
    for a in answers:
        assert a["proxy_timing"]["total_ms"] < 550                 # never the 600 ms of the slow samples
    assert np.isnan(answers[0]["safety"]["sample_actions"][:, 1:]).all()


def test_the_counting_factory_counts(tmp_path) -> None:
    """The instance count above is the policy server's connection count (one policy per connection)."""
    factory = Counting("pusht-expert")
    with PolicyServerThread(factory) as pol:
        clients = [WebsocketClientPolicy(pol.host, pol.port) for _ in range(2)]
        for c in clients:
            c.get_server_metadata()
            c._ws.close()
    assert factory.made == 2


def test_the_robot_records_the_sample_sets_and_offline_scoring_recomputes_them(tmp_path) -> None:
    """clients/episode.py records each chunk's sample set and numbers; lab/experiment/detection.py's views give the
    family exactly the proxy's per-chunk values back."""
    from safecontract.clients.episode import run_episode
    from safecontract.clients.runfolder import load_episode
    from safecontract.clients.tasks import make_task
    from safecontract.lab.experiment.detection import episode_views
    from safecontract.proxy.monitors.sample_dispersion import chunk_dispersion

    with stack(Counting(NOISY), tmp_path, samples=4, samples_wait=2.0) as (_, srv):
        task = make_task("pusht")
        task.max_steps = 40   # 10 chunks of K = 4
        record, task = run_episode(task, srv.ws_url, 0, 11, exec_steps=4, out_dir=tmp_path)
        task.close()
    assert "error" not in record, record.get("error")
    cost = record["safety"]["samples"]
    assert cost["n"] == 4 and cost["chunks"] == 10 and cost["extra_inferences"] == 30 and cost["missing"] == 0
    assert cost["sample_dispersion_entropy_max"] > 0 and cost["extra_wait_ms_median"] >= 0
    arrays = load_episode(tmp_path, 0)
    sets = arrays["sample_actions"]
    assert sets.shape == (10, 4, 8, 2)
    starts = np.flatnonzero(arrays["chunk_start"])
    np.testing.assert_array_equal(sets[:, 0, :4], arrays["raw_actions"].reshape(10, 4, 2))  # row 0: the robot's
    assert "safety_sample_actions" not in arrays     # whole sets per chunk, not per-step slices
    views = episode_views(arrays, [], None)
    assert len(views) == len(starts) == 10
    contract = Contract.box(lower=0.0, upper=512.0, max_delta=20.0, dim=2, name="pusht-box")
    scale = dispersion_scale(MonitorConfig.for_contract(contract), 2)
    prev = None
    for c, view in enumerate(views):
        again = chunk_dispersion(view.samples, prev, 4, scale)
        assert again["sample_dispersion_entropy"] == pytest.approx(arrays["sample_dispersion_entropy"][c], rel=1e-9)
        if c == 0:
            assert math.isnan(arrays["sample_dispersion_mmd"][c])
        else:
            assert again["sample_dispersion_mmd"] == pytest.approx(arrays["sample_dispersion_mmd"][c], rel=1e-9)
        prev = view.samples
    offline = offline_metrics(views, MonitorConfig.for_contract(contract), families=["sample_dispersion"])
    assert offline["sample_dispersion_entropy_max"] == pytest.approx(np.nanmax(arrays["sample_dispersion_entropy"]))
    assert offline["sample_dispersion_mmd_max"] == pytest.approx(np.nanmax(arrays["sample_dispersion_mmd"]))


# ------------------------------------------------------------------------------------------- the experiment


def test_the_experiment_takes_samples_as_an_identity_key_and_passes_it_to_every_proxy(tmp_path, capsys) -> None:
    from safecontract.cli import main
    from safecontract.lab.experiment.config import ExperimentConfig, ExperimentError
    from safecontract.lab.experiment.runs import _proxies

    cfg = ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=2, out=str(tmp_path), samples=4)
    cfg.validate()
    assert cfg.identity()["samples"] == 4
    assert all(spec.extra_args[:2] == ("--samples", "4") for spec in _proxies(cfg).values())
    off = ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=2, out=str(tmp_path))
    assert off.identity()["samples"] == 1 and all("--samples" not in s.extra_args for s in _proxies(off).values())
    with pytest.raises(ExperimentError, match=r"--samples must be an integer in 1\.\.16"):
        ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=2, out=str(tmp_path), samples=0).validate()
    assert main(["experiment", "--task", "pusht", "--policy", "pusht-expert", "--episodes", "2", "--samples", "17",
                 "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "--samples must be an integer in 1..16" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_the_experiment_table_prints_the_sample_cost() -> None:
    from safecontract.lab.experiment.analysis import sample_cost
    from safecontract.lab.report import _samples_section

    def arrays(inferences, received, wait):
        c = len(wait)
        return {"sample_actions": np.zeros((c, 4, 8, 2)), "sample_extra_inferences": np.asarray(inferences, float),
                "sample_received": np.asarray(received, float), "sample_extra_wait_ms": np.asarray(wait, float)}

    eps = [({}, arrays([3, 3, 3], [4, 4, 3], [2.0, 4.0, 50.0])),
           ({}, arrays([3, 0], [4, np.nan], [1.0, np.nan])),     # a hold: no samples on its 2nd chunk
           ({}, {"raw_actions": np.zeros((4, 2))})]              # recorded without samples
    cost = sample_cost(eps)
    assert cost == {"n": 4, "chunks": 4, "extra_inferences_per_chunk": 3.0, "missing_per_chunk": 0.25,
                    "extra_wait_ms_median": 3.0}
    assert sample_cost([({}, {"raw_actions": np.zeros((4, 2))})]) is None
    results = {"experiment": {"samples": 4},
               "policies": {"p": {"label": "P", "conditions": {"none": {"samples": cost}, "clip": {"samples": None}}}}}
    text = "\n".join(_samples_section(results))
    assert "N = 4 samples" in text and "| P | `none` | 4 | 3.00 | 0.25 | 3.0 |" in text and "| P | `clip` | –" in text
    assert _samples_section({"experiment": {"samples": 1}, "policies": {}}) == []


# ------------------------------------------------------------------------------------------- monitor selection


def test_selection_scores_sample_dispersion_from_chunk_records() -> None:
    from safecontract.clients.runfolder import select_episode
    from safecontract.proxy.selection.ranking import select_monitors

    rng = np.random.default_rng(1)
    episodes = []
    for i in range(12):
        ok = i % 2 == 0
        spread = 0.5 if ok else 20.0          # failures: samples that disagree
        c, n, h = 6, 4, 4
        base = np.cumsum(rng.normal(0, 1, (c * h, 2)), axis=0).reshape(c, h, 2) + 256
        sets = base[:, None] + rng.normal(0, spread, (c, n, h, 2))
        sets[:, 0] = base
        if i == 3:
            sets[2, 1] = np.nan               # a missing sample
        arrays = {"raw_actions": base.reshape(-1, 2), "chunk_start": np.tile([True, False, False, False], c),
                  "sample_actions": sets}
        episodes.append(select_episode(arrays, ok))
    assert episodes[3]["samples"][2][1] is None and len(episodes[0]["samples"]) == 6
    out = select_monitors({"episodes": episodes, "config": {"task": "pusht"}, "bootstrap": {"resamples": 100}})
    m = out["monitors"]["sample_dispersion_entropy_max"]
    assert m["auroc"] == 1.0 and m["n"] == 12
    # without sample records the family is excluded, never computed from invented data
    plain = [{k: v for k, v in e.items() if k != "samples"} for e in episodes]
    out = select_monitors({"episodes": plain, "config": {"task": "pusht"}, "bootstrap": {"resamples": 100}})
    assert "sample_dispersion_entropy_max" not in out["monitors"]
    assert "samples" in str(out["excluded"].get("sample_dispersion_entropy_max", ""))
    bad = [dict(e) for e in episodes]
    bad[0]["samples"] = [[[[1.0, 2.0, 3.0]]]] * 6     # D = 3 samples of a D = 2 policy
    with pytest.raises(ValueError, match=r"episodes\[0\]\.samples\[0\]: every sample must have the same"):
        select_monitors({"episodes": bad})
