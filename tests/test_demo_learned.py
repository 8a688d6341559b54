"""`safecontract demo`'s default on PushT: a shipped learned checkpoint, its own calibration rollouts (cached),
the policy alarm calibrated through the proxy's REST API, test episodes in distribution and under a shift, and
the detection table. Real policy server, real proxy, real robots (the shipped VQ-BeT: a chunk costs
milliseconds), small sizes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from safecontract.cli import main as cli_main
from safecontract.lab.demo_learned import DEFAULT_CHECKPOINT, format_learned_summary, rollout_cache

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

VQBET = DEFAULT_CHECKPOINT.parent / "vqbet_state-014000"


def _demo(out: Path, cache: Path, *extra: str) -> tuple[dict, str]:
    rc = cli_main(["demo", "--checkpoint", str(VQBET), "--out", str(out), "--cache-dir", str(cache), "--demos", "4",
                   "--calibration-episodes", "6", "--episodes", "3", "--nominal-episodes", "1", "--rerun", "off",
                   "--no-camera", "--policy-beta", "0.3", "--quiet", *extra])
    assert rc == 0
    return json.loads((out / "summary.json").read_text()), format_learned_summary(
        json.loads((out / "summary.json").read_text()))


@pytest.mark.slow
def test_the_default_demo_runs_a_learned_policy_with_its_own_alarm(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    summary, printed = _demo(tmp_path / "first", cache, "--shift", "block_scale=1.4")
    assert summary["flow"] == "learned" and summary["worlds"] == ["block_scale=1.4"]
    cal = summary["calibration_rollouts"]
    assert cal["episodes"] == 6 and cal["cached"] is False and cal["seeds"] == [2_000_000, 2_000_005]
    assert Path(cal["run_dir"]).is_relative_to(cache / "policy-rollouts")
    # the policy alarm went through the proxy's REST API: a new version of the contract, on this policy's rollouts
    alarm = summary["policy_alarm"]
    assert alarm["contract_version"] == 2 and alarm["monitor"] == "dynamics_residual" and alarm["n_episodes"] >= 5
    contract = json.loads((tmp_path / "first" / "contract.json").read_text())
    assert contract["metadata"]["policy_alarm"]["monitor"] == "dynamics_residual"
    assert summary["success"]["block_scale=1.4"][1] == 3 and summary["success"]["in_distribution"][1] == 3
    # the test episodes were guarded by the policy alarm (the proxy's detector is the policy monitor)
    rec = [json.loads(line) for line in
           (tmp_path / "first" / "episodes" / VQBET.name / "shift-block_scale=1.4" / "episodes.jsonl").open()]
    assert len(rec) == 3 and all(r["shift"] == "block_scale=1.4" for r in rec)
    assert {r["safety"]["detector"]["kind"] for r in rec} == {"policy_monitor"}
    assert {r["proxy_session"]["contract_version"] for r in rec} == {2}
    det = summary["detection"]
    assert "error" not in det and det["calibration_episodes"] == 6 and det["test_episodes"] == 3
    world = det["shifts"]["block_scale=1.4"]
    assert "dynamics_residual" in world["monitors"] and 0.0 <= world["length_only_balanced_accuracy"] <= 1.0
    assert summary["nominal"]["trust"]["steps_modified"] == 0  # clip never touches the expert
    assert "== detection" in printed and "length-only alarm" in printed and "live alarm" in printed

    # a second run reuses the cached rollouts (and says so): no calibration rollout runs again
    before = sorted(p.name for p in (Path(cal["run_dir"]) / "episodes").iterdir())
    again, _ = _demo(tmp_path / "second", cache, "--episodes", "2")
    assert again["calibration_rollouts"]["cached"] is True and again["worlds"] == ["block_scale=1.4"]
    assert sorted(p.name for p in (Path(cal["run_dir"]) / "episodes").iterdir()) == before
    assert again["policy_alarm"]["threshold"] == pytest.approx(alarm["threshold"])


def test_the_rollout_cache_key_follows_the_checkpoint_bytes_and_the_settings(tmp_path: Path) -> None:
    from safecontract.lab.demo import DemoOptions

    ckpt = tmp_path / "ckpt"
    shutil.copytree(VQBET, ckpt)
    opts = DemoOptions(cache_dir=tmp_path / "cache")
    key = rollout_cache(opts, ckpt)
    assert key.parent == tmp_path / "cache" / "policy-rollouts" and key.name.startswith("pusht-ckpt-")
    assert rollout_cache(DemoOptions(cache_dir=tmp_path / "cache"), ckpt) == key
    assert rollout_cache(DemoOptions(cache_dir=tmp_path / "cache", mode="monitor"), ckpt) != key
    assert rollout_cache(DemoOptions(cache_dir=tmp_path / "cache", seed=1), ckpt) != key
    (ckpt / "config.json").write_text((ckpt / "config.json").read_text() + " ")
    assert rollout_cache(opts, ckpt) != key


def test_a_recorded_rollout_is_the_chunk_record_the_rest_call_parses() -> None:
    from safecontract.clients.runfolder import policy_episode
    from safecontract.lab.experiment.detection import episode_views
    from safecontract.proxy.service.policy_body import parse_policy_calibration

    rng = np.random.default_rng(0)
    arrays = []
    for _ in range(5):
        raw = rng.normal(size=(11, 2)) * 10 + 200
        starts = np.zeros(11, dtype=bool)
        starts[[0, 4, 8]] = True
        arrays.append({"raw_actions": raw, "chunk_start": starts, "obs_observation.state": rng.normal(size=(11, 2)),
                       "obs_observation.environment_state": rng.normal(size=(11, 16))})
    keys = ["observation.environment_state", "observation.state"]
    body = {"policy": "p", "episodes": [policy_episode(a, i % 2 == 0, keys) for i, a in enumerate(arrays)]}
    assert [len(c) for c in body["episodes"][0]["chunks"]] == [4, 4, 3]
    parsed = parse_policy_calibration(json.loads(json.dumps(body)), "observation.state")
    assert parsed["observation_keys"] == keys and parsed["lengths"] == [11] * 5
    for views, a in zip(parsed["episodes"], arrays, strict=True):
        offline = episode_views(a, keys, "observation.state")
        assert len(views) == len(offline) == 3
        for v, w in zip(views, offline, strict=True):
            np.testing.assert_allclose(v.raw, w.raw)
            np.testing.assert_allclose(v.state, w.state)
            for k in keys:
                np.testing.assert_allclose(v.observation[k], w.observation[k])
    held = {**arrays[0], "raw_actions": np.where(np.arange(11)[:, None] == 3, np.nan, arrays[0]["raw_actions"])}
    assert policy_episode(held, True, keys) is None  # a held (non-finite) episode is not a calibration rollout


def test_the_summary_says_when_detection_could_not_be_scored() -> None:
    text = format_learned_summary({"success": {"in_distribution": [1, 3]},
                                   "detection": {"error": "4 usable calibration rollouts: the cross-fitting needs 5"},
                                   "live": {}})
    assert "not scored (4 usable calibration rollouts" in text and "in_distribution: 1/3" in text


def test_checkpoint_flag_errors_are_clear(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["demo", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "d")]) == 2
    assert "not a LeRobot checkpoint folder" in capsys.readouterr().err
    assert cli_main(["demo", "--synthetic", "--checkpoint", str(VQBET), "--out", str(tmp_path / "d")]) == 2
    assert "--checkpoint runs the learned-policy demo" in capsys.readouterr().err
    assert cli_main(["demo", "--calibration-episodes", "3", "--out", str(tmp_path / "d")]) == 2
    assert "--calibration-episodes must be >= 5" in capsys.readouterr().err


def test_the_finding_names_a_warning_only_where_the_intervals_part() -> None:
    from safecontract.lab.demo_learned import finding_lines

    def det(tpr_ci: list[float], fpr_ci: list[float]) -> dict:
        m = {"tpr_shift": 0.9, "tpr_shift_ci": tpr_ci, "fpr_id": 0.0, "fpr_id_ci": fpr_ci, "alarmed_failures": 9,
             "failures": 10, "lead_steps_median": 200.0}
        return {"in_distribution": {"successes": 4},
                "shifts": {"block_scale=1.4": {"monitors": {"dynamics_residual": m},
                                               "length_only_balanced_accuracy": 0.5}}}

    told = "\n".join(finding_lines(det([0.6, 0.98], [0.0, 0.49])))
    assert "the proxy warns before this shift's failures" in told and "9/10" in told and "0/4" in told
    assert "not told apart" in "\n".join(finding_lines(det([0.6, 0.98], [0.0, 0.7])))
    missing = det([0.6, 0.98], [0.0, 0.49])
    missing["shifts"]["block_scale=1.4"]["monitors"]["dynamics_residual"]["fpr_id_ci"] = None
    assert "not enough episodes" in "\n".join(finding_lines(missing))
    assert finding_lines({"error": "too few"}) == []
