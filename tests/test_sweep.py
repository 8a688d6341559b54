"""`safecontract sweep`: recalibrate at several (alpha, beta) and replay an experiment's monitor-mode runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from safecontract.cli import main
from safecontract.lab.demos import save_demos
from safecontract.lab.sweep import sweep_experiment

K = 8  # executed steps per chunk


def _path(rng: np.random.Generator, t: int = 120) -> np.ndarray:
    """A smooth PushT-like target path in pixels (inside the [0, 512]^2 workspace)."""
    start, end = rng.uniform(150, 350, 2), rng.uniform(150, 350, 2)
    s = np.linspace(0.0, 1.0, t)[:, None]
    return start + (end - start) * (3 * s**2 - 2 * s**3) + rng.normal(0.0, 0.3, (t, 2))


def _write_run(run: Path, episodes: list[tuple[np.ndarray, bool]]) -> None:
    (run / "episodes").mkdir(parents=True)
    with (run / "episodes.jsonl").open("w") as f:
        for i, (raw, success) in enumerate(episodes):
            starts = np.zeros(len(raw), dtype=bool)
            starts[::K] = True
            np.savez(run / "episodes" / f"{i:05d}.npz", raw_actions=raw, executed_actions=raw, chunk_start=starts)
            f.write(json.dumps({"index": i, "success": success, "steps": len(raw), "exec_steps": K,
                                "safety": {}}) + "\n")


def _experiment(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    exp = tmp_path / "exp"
    save_demos(exp / "demos" / "demos.npz", [_path(rng) for _ in range(30)])
    nominal = [(_path(rng), True) for _ in range(20)]
    frozen = []
    for _ in range(10):  # a policy that freezes for most of the episode, then jumps
        p = _path(rng)
        p[20:100] = p[20]
        frozen.append((p, False))
    _write_run(exp / "nominal" / "none", nominal)
    _write_run(exp / "frozen" / "none", frozen)
    (exp / "experiment.json").write_text(json.dumps({
        "config": {"task": "pusht", "seed": 0, "exec_steps": K},
        "folders": {"nominal": "nominal", "frozen": "frozen"}}))
    return exp


def test_sweep_recalibrates_every_pair_and_replays_each_policy(tmp_path: Path) -> None:
    exp = _experiment(tmp_path)
    result = sweep_experiment(exp, [0.05, 0.1], [0.05, 0.2])
    assert result["demos"] == 30 and sorted(result["policies"]) == ["frozen", "nominal"]
    rows = {(r["alpha"], r["beta"]): r for r in result["rows"]}
    assert set(rows) == {(0.05, 0.05), (0.05, 0.2), (0.1, 0.05), (0.1, 0.2)}
    for alpha in (0.05, 0.1):
        tight, loose = rows[(alpha, 0.05)], rows[(alpha, 0.2)]
        # A larger false-alarm budget can only lower the episode-level threshold.
        assert loose["threshold"] <= tight["threshold"] and loose["guarantee"] > tight["guarantee"]
        assert tight["n_episodes"] == 30
    for r in result["rows"]:
        nominal, frozen = r["per_policy"]["nominal"], r["per_policy"]["frozen"]
        assert nominal["false_alarms_on_successes"]["n"] == 20 and nominal["detection_on_failures"]["n"] == 0
        assert frozen["detection_on_failures"]["n"] == 10
        assert frozen["detection_on_failures"]["k"] == 10, r  # an 80-step freeze is caught at every setting
    # Fresh nominal episodes from the demos' own distribution rarely alarm at the tight budget.
    assert rows[(0.05, 0.05)]["per_policy"]["nominal"]["false_alarms_on_successes"]["k"] <= 3


def test_sweep_command_prints_a_table_and_refuses_a_non_experiment(tmp_path: Path, capsys) -> None:
    exp = _experiment(tmp_path)
    out_json = tmp_path / "sweep.json"
    assert main(["sweep", str(exp), "--alpha", "0.05", "--beta", "0.05", "--json", str(out_json)]) == 0
    text = capsys.readouterr().out
    assert "| 0.05 | 0.05 |" in text and "frozen: detected (failures)" in text
    assert json.loads(out_json.read_text())["rows"][0]["beta"] == 0.05
    assert main(["sweep", str(tmp_path)]) == 2
    assert "not an experiment folder" in capsys.readouterr().err
