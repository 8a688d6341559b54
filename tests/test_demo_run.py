"""`safecontract demo --synthetic` end to end, small: real policy server, real proxy, real robots, the .rrd read back
(the learned-policy default: tests/test_demo_learned.py).

Two runs: the synthetic sources, whose recording must hold what each robot saw (camera frames, its state) and
each session's panel; and learned sources, two tiny random-weight LeRobot ACT checkpoints found under
``$SAFECONTRACT_CHECKPOINTS/pusht``, which the demo must pick up and name as learned.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safecontract.cli import main as cli_main

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


def _demo(out: Path, *extra: str) -> dict:
    rc = cli_main(["demo", "--out", str(out), "--cache-dir", str(out.parent / "cache"), "--demos", "4",
                   "--quiet", *extra])
    assert rc == 0
    return json.loads((out / "summary.json").read_text())


def test_demo_records_what_each_robot_saw(tmp_path: Path) -> None:
    from safecontract.dashboard.readback import read_recording
    from safecontract.lab.demo_sources import TASK_PROFILES

    out = tmp_path / "demo"
    summary = _demo(out, "--synthetic", "--episodes", "2", "--nominal-episodes", "2")
    assert summary["sources"]["kind"] == "synthetic"
    assert list(summary["profiles"]) == list(TASK_PROFILES["pusht"])
    for entry in summary["profiles"].values():
        assert entry["summary"]["episodes"] == 2 and entry["summary"]["errors"] == 0
        assert "need at least 5" in entry["selection_error"]  # 2 episodes cannot be ranked, and it says so
        assert entry["trust"]["executed_steps"] > 0
    nominal = summary["nominal"]  # the expert alone: the trust numbers' reference row
    assert nominal["spec"] == "pusht-expert" and nominal["summary"]["episodes"] == 2
    assert nominal["trust"]["steps_modified"] == 0  # clip never touches the nominal expert's actions
    assert (out / "fig_auroc_heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(summary["timings"]) >= {"services_start_s", "calibration_s", "episodes_and_ranking_s"}

    rec = read_recording(out / "rerun.rrd")
    sessions = {e.split("/")[2] for e in rec if e.startswith("/sessions/")}
    assert len(sessions) == 6  # one proxy session per episode (2 nominal + 2 x 2)
    for sid in sessions:
        root = f"/sessions/{sid}"
        frames = rec[f"{root}/camera/observation.image"]
        assert len(frames) >= 1 and all(kind == "image/jpeg" and size > 500 for kind, size in frames.images)
        state = rec[f"{root}/state"].values()
        assert state.shape[1] == 2 and ((state >= 0) & (state <= 512)).all()  # the agent, in pixels
        actions = rec[f"{root}/actions/x"]
        assert len(actions) > len(frames)  # frames are sampled; the actions are every step
        panel = rec[f"{root}/panel"].texts[-1]
        assert "`pusht-demo`" in panel and "mode `clip`" in panel and "**Alarm state" in panel
        assert "source `/pusht-expert" in panel


def test_demo_uses_learned_checkpoints_when_present(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from safecontract.sim_server.policies.lerobot_policy import make_tiny_lerobot_checkpoint

    root = tmp_path / "checkpoints"
    for name, seed in (("act_small", 0), ("act_other", 1)):
        make_tiny_lerobot_checkpoint("act", root / "pusht" / name, horizon=10, seed=seed)
    monkeypatch.setenv("SAFECONTRACT_CHECKPOINTS", str(root))
    out = tmp_path / "learned"
    rc = cli_main(["demo", "--synthetic", "--out", str(out), "--cache-dir", str(tmp_path / "cache"), "--demos", "4",
                   "--episodes", "1", "--nominal-episodes", "0", "--workers", "1", "--rerun", "off"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "sources: 2 learned policies (LeRobot checkpoints found on disk)" in printed
    assert "SYNTHETIC" not in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sources"]["kind"] == "learned"
    assert sorted(Path(s).name for s in summary["profiles"]) == ["act_other", "act_small"]
    for entry in summary["profiles"].values():
        assert entry["summary"]["episodes"] == 1 and entry["summary"]["errors"] == 0
