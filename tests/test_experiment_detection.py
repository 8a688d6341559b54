"""`safecontract experiment --detection`: calibration rollouts on seeds of their own, thresholds from them,
scoring on the in-distribution and shifted test worlds; the analysis on synthetic run folders whose shifted
world answers the same actions differently, and the whole command end to end (slow)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from safecontract.lab.experiment import ExperimentConfig, ExperimentError, analyze_experiment
from safecontract.lab.experiment.config import CALIBRATION_SEED_OFFSET, policy_slugs
from safecontract.lab.experiment.detection import FOLDS, episode_views, observation_keys
from safecontract.lab.experiment.runs import calibration_cell, cells
from safecontract.lab.report import render_table
from safecontract.proxy import calibrate_contract

K, T = 4, 64


def _episode(rng: np.random.Generator, gain: float) -> dict[str, np.ndarray]:
    """A 2-D point that moves ``gain`` of the way to each executed target; the policy aims ahead of it."""
    s = rng.uniform(100, 400, size=2)
    v = rng.uniform(3, 5) * np.array([np.cos(a := rng.uniform(0, 0.3)), np.sin(a)])
    acts, states = [], []
    for t in range(T):
        if t % K == 0:
            plan = s + v * np.arange(1, K + 1)[:, None] + rng.normal(0, 0.3, size=(K, 2))
        states.append(s.copy())
        a = plan[t % K]
        acts.append(a)
        s = s + gain * (a - s)
    acts_arr = np.asarray(acts)
    return {"raw_actions": acts_arr, "executed_actions": acts_arr, "chunk_start": np.arange(T) % K == 0,
            "obs_observation.state": np.asarray(states), "obs_observation.environment_state": np.zeros((T, 3)),
            "obs_sim_state": np.ones((T, 5))}


def _write_run(run_dir: Path, outcomes: list[bool], gain: float, seed: int, shift: str | None) -> None:
    (run_dir / "episodes").mkdir(parents=True)
    rng = np.random.default_rng(seed)
    with (run_dir / "episodes.jsonl").open("w") as f:
        for i, ok in enumerate(outcomes):
            np.savez(run_dir / "episodes" / f"{i:05d}.npz", **_episode(rng, gain))
            f.write(json.dumps({"index": i, "seed": seed + i, "success": ok, "steps": T, "exec_steps": K,
                                "shift": shift, "safety": {"violations": {}, "holds": 0, "alarms": 0,
                                                           "modified_steps": 0}}) + "\n")


def test_config_cells_and_refusals(tmp_path: Path) -> None:
    cfg = ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=3, out=str(tmp_path), seed=7,
                           detection=True, calibration_episodes=11, shifts=["push=300"])
    cfg.validate()
    assert cfg.n_calibration == 11 and cfg.calibration_seed == 7 + CALIBRATION_SEED_OFFSET
    folders = policy_slugs(cfg.policies)
    assert calibration_cell(cfg, "pusht-expert", folders) == ("pusht-expert/calibration", "none")
    assert ("pusht-expert/calibration", "none", None) not in cells(cfg, "pusht-expert", folders)
    assert ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=3, out="x",
                            detection=True).n_calibration == 3
    assert cfg.identity()["detection"] is True and cfg.identity()["calibration_episodes"] == 11
    for bad, why in ((dict(calibration_episodes=5), "needs --detection"),
                     (dict(detection=True, calibration_episodes=1), ">= 2")):
        with pytest.raises(ExperimentError, match=why):
            ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=3, out="x", **bad).validate()


def test_episode_views_are_what_the_proxy_saw() -> None:
    arrays = _episode(np.random.default_rng(0), 0.5)
    views = episode_views(arrays, ["observation.state"], "observation.state")
    assert len(views) == T // K
    v = views[3]
    np.testing.assert_array_equal(v.executed, arrays["raw_actions"][12:16])
    np.testing.assert_array_equal(v.previous_raw, arrays["raw_actions"][8:12])
    np.testing.assert_array_equal(v.state, arrays["obs_observation.state"][12])
    assert set(v.observation) == {"observation.state"} and v.step_start == 12 and v.previous_executed == K
    # only LeRobot's observation.* keys every episode carries: never the privileged simulator state
    assert observation_keys([arrays, {k: x for k, x in arrays.items() if "environment" not in k}]) == [
        "observation.state"]


def test_detection_scores_a_world_that_answers_differently(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    demos = [np.cumsum(rng.normal(0, 2.0, (80, 2)), axis=0) + 256 for _ in range(6)]
    contract, _ = calibrate_contract(demos, envelope=(np.zeros(2), np.full(2, 512.0)), seed=0,
                                     state_key="observation.state")
    cfg = ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=24, out=str(tmp_path),
                           conditions=["none"], demos=6, resamples=100, prefixes=[25], beta=0.1,
                           shifts=["damping=0.5", "cog=0,90"], progress=False, detection=True, calibration_episodes=40)
    cfg.validate()
    folders = policy_slugs(cfg.policies)
    half = [i % 2 == 0 for i in range(24)]
    for n, spec in enumerate(cfg.policies):
        _write_run(tmp_path / folders[spec] / "calibration", [i % 2 == 0 for i in range(40)], 0.5, 100 + n, None)
        _write_run(tmp_path / folders[spec] / "none", half, 0.5, 200 + n, None)
        # the same policy in a stiffer world: every episode fails; a benign world: as in distribution
        _write_run(tmp_path / folders[spec] / "shift-damping=0.5", [False] * 24, 0.9, 300 + n, "damping=0.5")
        _write_run(tmp_path / folders[spec] / "shift-cog=0_90", half, 0.5, 400 + n, "cog=0,90")
    results = analyze_experiment(tmp_path, cfg, folders, contract.to_dict(), demos)
    assert results["experiment"]["calibration_seeds"] == [CALIBRATION_SEED_OFFSET, CALIBRATION_SEED_OFFSET + 39]
    det = results["policies"]["pusht-expert"]["detection"]
    assert det["calibration_episodes"] == 40 and det["test_episodes"] == 24
    assert det["calibrated_on"] == "successes" and det["calibration"]["n_episodes"] == 20
    assert det["fit"]["folds"] == FOLDS and det["fit"]["observation_keys"] == [
        "observation.environment_state", "observation.state"]
    assert det["fit"]["families"]["dynamics_consistency"]["relative"] is True
    assert "episode_length" not in det["in_distribution"]["monitors"]   # the baseline, not a monitor
    hard = det["shifts"]["damping=0.5"]
    assert hard["success"] == 0.0 and hard["expert_success"] == 0.0
    dyn = hard["monitors"]["dynamics_residual"]
    assert dyn["tpr_shift"] >= 0.9 and dyn["balanced_accuracy"] >= 0.85 and dyn["lead_steps_median"] > 0
    assert hard["monitors"][hard["best"]]["balanced_accuracy"] >= dyn["balanced_accuracy"]
    assert abs(hard["length_only_balanced_accuracy"] - 0.5) < 1e-9   # every episode lasts T steps
    assert "dynamics_residual+observation_novelty" in hard["monitors"] or \
        "observation_novelty+dynamics_residual" in hard["monitors"]
    benign = det["shifts"]["cog=0,90"]["monitors"]["dynamics_residual"]
    assert benign["fpr_shift"] <= 0.4   # the same world under another name: no more alarms than nominal
    # the in-distribution FPR stays near beta (Wilson interval includes it)
    fpr = det["in_distribution"]["monitors"]["dynamics_residual"]
    assert fpr["fpr_id_ci"][0] <= 0.1
    table = render_table(results)
    assert "## Failure detection: thresholds from each policy's own rollouts" in table
    assert "#### `damping=0.5`" in table and "seeds 2000000–2000039" in table


def test_experiment_detection_end_to_end(tmp_path: Path) -> None:
    from safecontract.cli import main as cli_main

    out = tmp_path / "exp"
    rc = cli_main(["experiment", "--task", "pusht", "--policy", "pusht-expert+stall", "--episodes", "2",
                   "--calibration-episodes", "5", "--detection", "--shift", "push=300", "--conditions", "none",
                   "--demos", "3", "--max-steps", "60", "--resamples", "100", "--out", str(out), "--no-rerun",
                   "--no-progress", "--workers", "2"])
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    for entry in results["policies"].values():
        det = entry["detection"]
        assert det["seeds"] == {"calibration": [CALIBRATION_SEED_OFFSET, CALIBRATION_SEED_OFFSET + 4], "test": [0, 1]}
        assert det["calibration_episodes"] == 5 and set(det["shifts"]) == {"push=300"}
        assert det["fit"]["observation_keys"] == ["observation.environment_state", "observation.state"]
        cal = [json.loads(line) for line in (out / entry["folder"] / "calibration" / "episodes.jsonl").open()]
        assert sorted(r["seed"] for r in cal) == [CALIBRATION_SEED_OFFSET + i for i in range(5)]   # (in finish order)
        with np.load(out / entry["folder"] / "calibration" / "episodes" / "00000.npz") as z:
            steps = z["raw_actions"].shape[0]
            assert z["obs_observation.state"].shape == (steps, 2)
            assert z["obs_observation.environment_state"].shape == (steps, 16)
    assert "## Failure detection" in (out / "table.md").read_text()
    # re-scored at the folder's own beta, the study is what results.json holds; at another, the thresholds move
    from safecontract.lab.experiment.rescore import main as rescore_main

    assert rescore_main([str(out), "--beta", "0.05", "--beta", "0.5", "--out", str(tmp_path / "r.json")]) == 0
    scored = json.loads((tmp_path / "r.json").read_text())
    for spec, entry in results["policies"].items():
        assert scored["0.05"][spec]["shifts"] == entry["detection"]["shifts"]
        assert scored["0.5"][spec]["calibration"]["rank"] < entry["detection"]["calibration"]["rank"]
    assert rescore_main([str(out), "--beta", "2"]) == 2
