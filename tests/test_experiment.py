"""`safecontract experiment` end to end, and its analysis against the per-episode records.

The real stack runs here (policy server + one proxy per condition, loopback), with two synthetic fault
profiles of the PushT expert chosen to give a mix of outcomes quickly: ``spike:p=0.01`` (rare jumps;
the expert still succeeds in 2 of the first 3 seeds within 115 steps) and ``noise:sigma=25`` (fails,
and drives the change detector to alarm). Episodes are capped at 115 steps via the task's
``max_steps`` to keep the whole file within its time budget.
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from safecontract.clients.runfolder import read_index, select_body_from_run
from safecontract.lab.experiment import (
    ExperimentConfig,
    ExperimentError,
    analyze_experiment,
    analyze_folder,
    monitor_config_for,
    policy_label,
    policy_slugs,
    replay_alarms,
    run_experiment,
    trust_summary,
)
from safecontract.lab.report import render_table
from safecontract.proxy.guard import calibrate_contract
from safecontract.proxy.selection.ranking import select_monitors
from safecontract.proxy.selection.stats import fisher_exact_p

POLICIES = ["pusht-expert+spike:p=0.01", "pusht-expert+noise:sigma=25"]


def _cfg(out: Path, **kw: Any) -> ExperimentConfig:
    # nominal=False: the pure-expert row is tested apart (test_nominal_row_...), it would only add run time here.
    base = dict(task="pusht", policies=list(POLICIES), episodes=3, out=str(out), seed=0, conditions=["none", "clip"],
                demos=3, task_kwargs={"max_steps": 115}, resamples=200, progress=False, nominal=False)
    base.update(kw)
    return ExperimentConfig(**base)


def _without_timings(results: dict[str, Any]) -> dict[str, Any]:
    r = copy.deepcopy(results)
    r.pop("timings", None)
    return r


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    # Independent of proxy.stats: the formula of algorithms.md §5.
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, c - h), min(1.0, c + h)


def _check_trust_against_records(trust: dict[str, Any], recs: dict[int, dict[str, Any]], run_dir: Path, label: str,
                                 cond: str, table: str) -> None:
    """The trust numbers and their table row equal what the episode records (and arrays) say."""
    executed = sum(r["steps"] for r in recs.values())
    modified = sum(r["safety"]["executed_modified_steps"] for r in recs.values())
    # The record's count is the arrays' count: executed steps that differ from the raw action.
    from_arrays = 0
    for i in recs:
        with np.load(run_dir / "episodes" / f"{i:05d}.npz") as z:
            from_arrays += int(np.any(z["executed_actions"] != z["raw_actions"], axis=1).sum())
    assert modified == from_arrays
    assert (trust["executed_steps"], trust["steps_modified"]) == (executed, modified)
    assert trust["steps_modified_fraction"] == pytest.approx(modified / executed, abs=1e-6)
    succ = [r for r in recs.values() if r["success"]]
    fail = [r for r in recs.values() if not r["success"]]
    fa = sum(1 for r in succ if r["safety"]["alarms"] > 0)
    det = [r for r in fail if r["safety"]["alarms"] > 0]
    assert (trust["false_alarms_on_successes"]["k"], trust["false_alarms_on_successes"]["n"]) == (fa, len(succ))
    assert (trust["detection_on_failures"]["k"], trust["detection_on_failures"]["n"]) == (len(det), len(fail))
    leads = sorted(r["steps"] - r["safety"]["first_alarm_step"] if r["safety"]["first_alarm_step"] is not None else 0
                   for r in det)
    assert trust["lead_time_steps"]["values"] == leads
    for r in recs.values():  # the robot is told of an alarm no earlier than the proxy counts one
        assert (r["safety"]["first_alarm_step"] is None) or r["safety"]["alarms"] > 0

    def cell(k: int, n: int) -> str:
        if n == 0:
            return "–"
        lo, hi = _wilson(k, n)
        return f"{k}/{n} [{lo:.2f}, {hi:.2f}]"

    mod = f"{modified}/{executed} ({100 * modified / executed:.2f} %)"
    row = (f"| {label} | `{cond}` | {len(succ)}/{len(recs)} | {mod} | {cell(fa, len(succ))} | "
           f"{cell(len(det), len(fail))} |")
    assert row in table, row


@pytest.fixture(scope="module")
def run_a(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("exp") / "a"
    return out, run_experiment(_cfg(out))


def test_table_matches_episode_records(run_a: tuple[Path, dict[str, Any]]) -> None:
    out, results = run_a
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(results))
    folders = json.loads((out / "experiment.json").read_text())["folders"]
    table = (out / "table.md").read_text()
    outcomes = set()
    for spec in POLICIES:
        pol = results["policies"][spec]
        assert pol["label"] == f"{spec} (synthetic fault profile)"
        assert pol["label"] in table
        for cond in ("none", "clip"):
            run_dir = out / folders[spec] / cond
            recs = read_index(run_dir)
            assert sorted(recs) == [0, 1, 2]
            assert [recs[i]["seed"] for i in range(3)] == [0, 1, 2]  # the SAME seeds in every cell
            assert all(r.get("server_policy") == spec for r in recs.values())
            k = sum(1 for r in recs.values() if r["success"])
            outcomes.update(r["success"] for r in recs.values())
            c = pol["conditions"][cond]
            assert (c["episodes"], c["successes"]) == (3, k)
            lo, hi = _wilson(k, 3)
            assert c["wilson_ci95"] == pytest.approx([lo, hi], abs=1e-6)
            viol: dict[str, int] = {}
            for r in recs.values():
                for kind, v in r["safety"]["violations"].items():
                    viol[kind] = viol.get(kind, 0) + v
            assert c["violations"] == viol
            assert c["violations_total"] == sum(viol.values())
            assert c["holds"] == sum(r["safety"]["holds"] for r in recs.values())
            assert c["alarms"] == sum(r["safety"]["alarms"] for r in recs.values())
            row = f"| {pol['label']} | `{cond}` | {k}/3 ({100 * k / 3:.0f} %) | [{lo:.2f}, {hi:.2f}] |"
            assert row in table
            _check_trust_against_records(c["trust"], recs, run_dir, pol["label"], cond, table)
            # The replay of the recorded raw chunks reproduces the proxy's own alarm flags exactly.
            assert pol["alarms"][cond]["replay_alarm_mismatches"] == 0
            # A run folder the select command / dashboard can reopen.
            body = select_body_from_run(run_dir)
            assert len(body["episodes"]) == 3
        ref = pol["conditions"]["none"]
        clip = pol["conditions"]["clip"]
        assert clip["fisher_p_vs_none"] == pytest.approx(
            fisher_exact_p(clip["successes"], 3, ref["successes"], 3), abs=1e-6)
        # 3 episodes are too few for an AUROC: the refusal is recorded and shown, not papered over.
        assert "need at least 5" in pol["selection"]["error"]
    assert outcomes == {True, False}
    # Monitor-only (none) never changes an action; clip does.
    none_mod = sum(results["policies"][s]["conditions"]["none"]["modified_steps"] for s in POLICIES)
    clip_mod = sum(results["policies"][s]["conditions"]["clip"]["modified_steps"] for s in POLICIES)
    assert none_mod == 0 and clip_mod > 0
    assert sum(results["policies"][s]["conditions"]["none"]["trust"]["steps_modified"] for s in POLICIES) == 0
    assert results["experiment"]["contract"]["state_key"] == "observation.state"
    assert results["experiment"]["beta"] == 0.05 and results["experiment"]["alpha"] == 0.05
    assert results["policies"][POLICIES[1]]["conditions"]["none"]["alarms"] > 0
    for fig in ("fig_auroc.png", "fig_auroc_heatmap.png", "fig_violations.png"):
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_folder_reopens_in_the_dashboard_and_in_select(run_a: tuple[Path, dict[str, Any]]) -> None:
    from safecontract.commands.select import load_body
    from safecontract.dashboard.readback import read_recording

    out, results = run_a
    recordings = sorted((out / "recordings").glob("*.rrd"))
    assert {p.name.split("-group")[0] for p in recordings} == {"none", "clip"}
    for rec in recordings:
        entities = read_recording(rec)
        assert any("/sessions/" in e and "/actions" in e for e in entities), sorted(entities)[:10]
    folders = sorted(d for d in out.iterdir() if (d / "none" / "episodes.jsonl").exists())
    assert len(folders) == len(POLICIES) == len(results["policies"])
    for folder in folders:
        body = load_body(str(folder / "none"))  # what `safecontract select DIR/<policy>/none` reads
        # Each episode carries its recorded steps, as chunk records (the chunk boundaries the proxy saw).
        assert len(body["episodes"]) == 3 and all("chunks" in e and "actions" not in e for e in body["episodes"])
        assert all(sum(len(c) for c in e["chunks"]) >= len(e["chunks"]) >= 1 for e in body["episodes"])


def test_same_command_same_table(run_a: tuple[Path, dict[str, Any]], tmp_path: Path,
                                 monkeypatch: pytest.MonkeyPatch) -> None:
    out_a, results_a = run_a
    monkeypatch.chdir(tmp_path)  # a relative --out: the proxies run in folders of their own, one database for all
    results_b = run_experiment(_cfg(Path("b")))
    assert _without_timings(results_b) == _without_timings(results_a)
    assert (tmp_path / "b" / "table.md").read_text() == (out_a / "table.md").read_text()


def test_resume_after_lost_records_and_config_check(run_a: tuple[Path, dict[str, Any]]) -> None:
    out, results = run_a
    folders = json.loads((out / "experiment.json").read_text())["folders"]
    index = out / folders[POLICIES[1]] / "clip" / "episodes.jsonl"
    lines = index.read_text().splitlines()
    kept = [ln for ln in lines if json.loads(ln)["index"] == 0]
    index.write_text("\n".join(kept) + "\n")
    (out / "results.json").unlink()
    again = run_experiment(_cfg(out))
    assert _without_timings(again) == _without_timings(results)
    assert sorted(read_index(index.parent)) == [0, 1, 2]
    assert len(index.read_text().splitlines()) == 3  # only the two lost episodes ran again
    # Re-analysing the folder alone (no services) gives the same numbers and keeps the run's timings.
    reanalysed = analyze_folder(out)
    assert _without_timings(reanalysed) == _without_timings(results)
    assert reanalysed["timings"] == again["timings"]
    with pytest.raises(ExperimentError, match="episodes: folder has 3, asked 4"):
        run_experiment(_cfg(out, episodes=4))
    with pytest.raises(ExperimentError, match="must include 'none'"):
        run_experiment(_cfg(out, conditions=["clip"]))


def test_ray_backend_matches_local(run_a: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    out_a, _ = run_a
    try:
        # "local": the experiment starts a Ray instance bounded to --workers CPUs, and shuts it down.
        res = run_experiment(_cfg(tmp_path / "ray", policies=[POLICIES[0]], conditions=["none"], episodes=2,
                                  ray="local", workers=2))
        assert not ray.is_initialized()
    finally:
        if ray.is_initialized():
            ray.shutdown()
    folders = json.loads((out_a / "experiment.json").read_text())["folders"]
    local = read_index(out_a / folders[POLICIES[0]] / "none")
    remote = read_index(tmp_path / "ray" / folders[POLICIES[0]] / "none")
    assert sorted(remote) == [0, 1]
    for i in (0, 1):
        assert (remote[i]["success"], remote[i]["steps"]) == (local[i]["success"], local[i]["steps"])
        a = np.load(out_a / folders[POLICIES[0]] / "none" / "episodes" / f"{i:05d}.npz")["raw_actions"]
        b = np.load(tmp_path / "ray" / folders[POLICIES[0]] / "none" / "episodes" / f"{i:05d}.npz")["raw_actions"]
        np.testing.assert_array_equal(a, b)
    run_json = json.loads((tmp_path / "ray" / folders[POLICIES[0]] / "none" / "run.json").read_text())
    assert run_json["backend"] == "ray"
    assert res["policies"][POLICIES[0]]["conditions"]["none"]["episodes"] == 2


# ---------------------------------------------------------------------------------------------
# The analysis on a synthetic experiment folder (no services): enough episodes for every statistic.
# ---------------------------------------------------------------------------------------------
def _write_run(run_dir: Path, episodes: list[tuple[bool, np.ndarray]], k: int) -> None:
    (run_dir / "episodes").mkdir(parents=True)
    with (run_dir / "episodes.jsonl").open("w") as f:
        for i, (ok, acts) in enumerate(episodes):
            starts = np.zeros(len(acts), bool)
            starts[::k] = True
            np.savez(run_dir / "episodes" / f"{i:05d}.npz", raw_actions=acts, executed_actions=acts,
                     chunk_start=starts)
            f.write(json.dumps({"index": i, "seed": i, "success": ok, "steps": len(acts), "exec_steps": k,
                                "safety": {"violations": {"velocity": i}, "holds": 0, "alarms": None,
                                           "modified_steps": 0}}) + "\n")


def test_analysis_statistics_on_synthetic_folder(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    demos = [np.cumsum(rng.normal(0, 2.0, (120, 2)), axis=0) + 256 for _ in range(6)]
    contract, _ = calibrate_contract(demos, envelope=(np.zeros(2), np.full(2, 512.0)), seed=0)
    episodes: list[tuple[bool, np.ndarray]] = []
    for i in range(16):
        ok = i % 2 == 0
        n = 90 + i if ok else 200
        scale = 2.0 if ok else 2.0 + 0.6 * i  # failures get jumpier, and they are time-outs (length confound)
        episodes.append((ok, np.cumsum(rng.normal(0, scale, (n, 2)), axis=0) + 256))
    cfg = ExperimentConfig(task="pusht", policies=["pusht-expert+quantize"], episodes=16, out=str(tmp_path),
                           conditions=["none"], demos=6, resamples=200, prefixes=[25, 95, 150], progress=False)
    folders = policy_slugs(cfg.policies)
    _write_run(tmp_path / folders[cfg.policies[0]] / "none", episodes, k=8)
    cdict = contract.to_dict()
    results = analyze_experiment(tmp_path, cfg, folders, cdict, demos)
    pol = results["policies"][cfg.policies[0]]
    config = monitor_config_for(cdict, demos)

    direct = select_monitors({"episodes": [{"success": ok, "actions": a.tolist()} for ok, a in episodes],
                              "config": config.to_dict(), "bootstrap": {"resamples": 200, "seed": 0}})
    sel = pol["selection"]
    for name, m in direct["monitors"].items():
        assert sel["monitors"][name]["auroc"] == pytest.approx(m["auroc"], abs=1e-6)
        assert sel["monitors"][name]["p_holm"] == pytest.approx(m["p_holm"], abs=1e-6)
        assert sel["monitors"][name]["ci95"] == pytest.approx(m["ci95"], abs=1e-6)
    assert sel["baselines"]["episode_length"]["auroc"] == 1.0
    assert sel["recommended"] == direct["recommended"]
    assert any("LENGTH CONFOUND" in w for w in sel["warnings"])

    # Fixed prefix: every episode runs >= 90 steps, so k=25 and k=95 differ only in who is still running.
    p25, p95, p150 = (pol["prefix_selection"][k] for k in ("25", "95", "150"))
    assert (p25["n_success"], p25["n_failure"], p25["n_running"]) == (8, 8, 16)
    n_succ_95 = sum(1 for ok, a in episodes if ok and len(a) >= 95)
    assert (p95["n_success"], p95["n_failure"]) == (n_succ_95, 8) == (5, 8)
    assert p150["n_running"] == 8 and "need at least 5" in p150["error"]
    pre = select_monitors({"episodes": [{"success": ok, "actions": a[:25].tolist()} for ok, a in episodes],
                           "config": config.to_dict(), "bootstrap": {"resamples": 200, "seed": 0}})
    assert p25["monitors"]["jerk_rms"]["auroc"] == pytest.approx(pre["monitors"]["jerk_rms"]["auroc"], abs=1e-6)
    assert p25["baselines"]["episode_length"]["constant"] is True  # a prefix cannot see the length

    # Lead times: recompute the first alarm chunk independently of replay_alarms' bookkeeping.
    from safecontract.proxy.guard import SafetyGuard

    guard = SafetyGuard(contract, "monitor", executed_steps=8)
    leads, false_alarms = [], 0
    for ok, a in episodes:
        guard.reset()
        first = next((s for s in range(0, len(a), 8) if guard.step(a[s:s + 8])[1].alarm), None)
        if first is not None and not ok:
            leads.append(len(a) - first)
        false_alarms += int(ok and first is not None)
    al = pol["alarms"]["none"]
    assert al["lead_time_steps"]["values"] == sorted(leads)
    assert al["detection_on_failures"]["k"] == len(leads) > 0
    assert al["false_alarms_on_successes"]["k"] == false_alarms
    assert al["replay_alarm_mismatches"] == 0  # records without a proxy alarm count are not compared

    table = render_table(results)
    assert "pusht-expert+quantize (synthetic fault profile)" in table
    auroc_row = next(ln for ln in table.splitlines() if ln.startswith("| Jerk RMS (corrected) |"))
    m = sel["monitors"]["jerk_rms"]
    assert f"{m['auroc']:.2f} [{m['ci95'][0]:.2f}, {m['ci95'][1]:.2f}]" in auroc_row
    assert replay_alarms([], cdict, 8)["detection_on_failures"]["n"] == 0


def test_labels_and_slugs() -> None:
    assert policy_label("pusht-expert") == "pusht-expert (scripted)"
    assert policy_label("pusht-expert+quantize") == "pusht-expert+quantize (synthetic fault profile)"
    assert policy_label("ws://127.0.0.1:8000") == "ws://127.0.0.1:8000 (external policy server)"
    slugs = policy_slugs(["a:b=1", "a_b=1", "ws://h:1/x"])
    assert len(set(slugs.values())) == 3
    assert all("/" not in s and ":" not in s for s in slugs.values())


def test_cli_refuses_bad_options_before_starting_anything(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from safecontract.cli import main as cli_main

    rc = cli_main(["experiment", "--task", "pusht", "--policy", "pusht-expert", "--episodes", "2",
                   "--conditions", "clip,scale", "--out", str(tmp_path / "x"), "--no-progress"])
    assert rc == 2
    assert "must include 'none'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_trust_summary_counts_from_records() -> None:
    ex = np.zeros((10, 2))
    raw = ex.copy()
    raw[3] = np.nan  # a held step: modified
    raw[7, 1] = 1.0  # a clipped step: modified
    eps = [
        ({"success": True, "steps": 10, "safety": {"alarms": 0, "first_alarm_step": None}},
         {"executed_actions": ex, "raw_actions": raw}),  # no executed_modified_steps: counted from arrays (2)
        ({"success": True, "steps": 20, "safety": {"alarms": 2, "first_alarm_step": 8, "executed_modified_steps": 1}},
         {"executed_actions": ex, "raw_actions": ex}),
        ({"success": False, "steps": 30, "safety": {"alarms": 1, "first_alarm_step": 10, "executed_modified_steps": 0}},
         {"executed_actions": ex, "raw_actions": ex}),
        # Alarmed on its last chunk only (the proxy's count), never told to the robot: lead time 0.
        ({"success": False, "steps": 40,
          "safety": {"alarms": 1, "first_alarm_step": None, "executed_modified_steps": 0}},
         {"executed_actions": ex, "raw_actions": ex}),
        ({"success": False, "steps": 50,
          "safety": {"alarms": 0, "first_alarm_step": None, "executed_modified_steps": 4}},
         {"executed_actions": ex, "raw_actions": ex}),
        ({"success": False, "steps": 5, "safety": None}, {"executed_actions": ex, "raw_actions": ex}),  # no proxy
    ]
    t = trust_summary(eps)
    assert (t["executed_steps"], t["steps_modified"]) == (155, 7)
    assert t["steps_modified_fraction"] == pytest.approx(7 / 155, abs=1e-6)
    assert (t["false_alarms_on_successes"]["k"], t["false_alarms_on_successes"]["n"]) == (1, 2)
    assert t["false_alarms_on_successes"]["wilson_ci95"] == pytest.approx(list(_wilson(1, 2)), abs=1e-6)
    assert (t["detection_on_failures"]["k"], t["detection_on_failures"]["n"]) == (2, 3)
    assert t["lead_time_steps"]["values"] == [0, 20] and t["lead_time_steps"]["median"] == 10
    empty = trust_summary([])
    assert empty["steps_modified_fraction"] is None and empty["detection_on_failures"]["rate"] is None


def test_nominal_row_is_the_tasks_expert_first() -> None:
    cfg = ExperimentConfig(task="pusht", policies=["pusht-expert+stall"], episodes=2, out="x")
    assert cfg.with_nominal().policies == ["pusht-expert", "pusht-expert+stall"]
    assert cfg.with_nominal().with_nominal().policies == ["pusht-expert", "pusht-expert+stall"]
    assert ExperimentConfig(task="aloha-transfer-cube", policies=["aloha-expert+noise"], episodes=2,
                            out="x").with_nominal().policies[0] == "aloha-expert"
    assert ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=2, out="x").with_nominal().policies \
        == ["pusht-expert"]
    assert ExperimentConfig(task="pusht", policies=["a"], episodes=2, out="x", nominal=False).with_nominal().policies \
        == ["a"]
    # The CLI: --alpha / --beta reach the config, and a bad beta is refused before anything starts.
    from safecontract.cli import main as cli_main

    with pytest.raises(SystemExit):
        cli_main(["experiment", "--help"])
    assert cli_main(["experiment", "--task", "pusht", "--policy", "pusht-expert", "--episodes", "2",
                     "--beta", "1.5", "--out", "/nonexistent/x", "--no-progress"]) == 2


def test_a_relative_checkpoint_folder_reaches_the_stack_as_an_absolute_path(tmp_path, monkeypatch) -> None:
    # The stack's processes run in their run folder: ./checkpoints/x must not be resolved against it.
    from safecontract.lab.stack import absolute_local_spec

    (tmp_path / "checkpoints" / "x").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    assert absolute_local_spec("checkpoints/x") == str(tmp_path / "checkpoints" / "x")
    assert absolute_local_spec("pusht-expert+stall:p=0.1") == "pusht-expert+stall:p=0.1"
