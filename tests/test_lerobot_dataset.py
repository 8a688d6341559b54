"""Demonstrations as a LeRobotDataset: write (LeRobot's own API), read back (LeRobot and pyarrow),
calibrate from the folder (CLI and the REST body helper). Small: a few short episodes, no Hub."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from safecontract.cli import main as cli_main
from safecontract.formats import is_lerobot_dataset, lerobot_state_key, load_episodes, save_episodes_npz
from safecontract.lab.demos import calibration_payload, record_demos
from safecontract.lab.lerobot_dataset import LeRobotDatasetWriter, write_lerobot_dataset

os.environ.setdefault("HF_HUB_OFFLINE", "1")
LENGTHS = (5, 8, 3)


def _episodes(lengths: tuple[int, ...] = LENGTHS) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(7)
    return [{"observation.state": rng.uniform(0, 512, (t, 2)),
             "observation.environment_state": rng.uniform(0, 512, (t, 16)),
             "action": rng.uniform(0, 512, (t, 2))} for t in lengths]


def _lerobot(root: Path) -> Any:  # a LeRobotDataset, imported lazily (torch is slow to import)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root)


def test_written_dataset_reads_back_with_lerobot_frames_boundaries_and_dtypes(tmp_path: Path) -> None:
    eps = _episodes()
    root = write_lerobot_dataset(tmp_path / "ds", eps, task="pusht", records=[{"seed": i} for i in range(3)])
    ds = _lerobot(root)
    assert ds.meta.total_episodes == 3 and len(ds) == sum(LENGTHS) and ds.fps == 10
    assert ds.meta.features["observation.state"]["shape"] == (2,)
    assert ds.meta.features["observation.environment_state"]["shape"] == (16,)
    index = 0
    for e, ep in enumerate(eps):
        for t in range(len(ep["action"])):
            frame = ds[index]
            assert int(frame["episode_index"]) == e and int(frame["frame_index"]) == t
            for key in ("observation.state", "observation.environment_state", "action"):
                assert str(frame[key].dtype) == "torch.float32"
                np.testing.assert_array_equal(frame[key].numpy(), ep[key][t].astype(np.float32))
            assert frame["task"] == "Push the T-shaped block onto the T-shaped target."
            index += 1
    # The torch-free reader calibration uses: the same actions, split at the same boundaries.
    actions = load_episodes(root)
    assert [len(a) for a in actions] == list(LENGTHS) and all(a.dtype == np.float64 for a in actions)
    for a, ep in zip(actions, eps, strict=True):
        np.testing.assert_array_equal(a, ep["action"].astype(np.float32).astype(np.float64))
    assert lerobot_state_key(root) == "observation.state"
    side = json.loads((root / "meta" / "safecontract.json").read_text())
    assert side["task"] == "pusht" and [r["seed"] for r in side["episodes"]] == [0, 1, 2]
    # Writing again over a dataset replaces it; a folder with other files is refused.
    write_lerobot_dataset(root, eps[:1], task="pusht")
    assert [len(a) for a in load_episodes(root)] == [LENGTHS[0]]
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a LeRobotDataset"):
        write_lerobot_dataset(other, eps, task="pusht")
    assert (other / "keep.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="no 'action'"):
        write_lerobot_dataset(tmp_path / "x", [{"observation.state": np.zeros((2, 2))}], task="pusht")
    # An episode-by-episode write that fails half way leaves the old dataset as it was, and no leftovers.
    with LeRobotDatasetWriter(root, task="pusht") as writer:
        writer.add_episode(eps[1])
        with pytest.raises(ValueError, match="shapes"):
            writer.add_episode({"action": np.zeros((4, 3))})
    # (left without close(): discarded)
    assert [len(a) for a in load_episodes(root)] == [LENGTHS[0]]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "other"]


def test_recorded_pusht_frames_pair_each_action_with_the_observation_before_it(tmp_path: Path) -> None:
    from safecontract.clients.pusht import PushTTask

    summary = record_demos("pusht", 2, 1000, tmp_path / "ds", out_format="lerobot", keep_failed=True,
                           task_kw={"max_steps": 12}, progress=False)
    assert summary.kept == 2 and summary.frames == 24
    ds = _lerobot(tmp_path / "ds")
    assert ds.meta.total_episodes == 2 and len(ds) == 24
    actions = load_episodes(tmp_path / "ds")
    task = PushTTask()
    try:
        for e, seed in enumerate((1000, 1001)):
            obs = task.reset(seed)  # replay the recorded actions: each frame holds the obs seen before its step
            for t, action in enumerate(actions[e]):
                frame = ds[e * 12 + t]
                for key in ("observation.state", "observation.environment_state"):
                    np.testing.assert_allclose(frame[key].numpy(), obs[key].astype(np.float32), rtol=0, atol=1e-3)
                obs, _, _ = task.step(action)
    finally:
        task.close()
    # The npz recording of the same seeds has the same actions (to float32 precision).
    record_demos("pusht", 2, 1000, tmp_path / "same.npz", keep_failed=True, task_kw={"max_steps": 12},
                 progress=False)
    for a, b in zip(actions, load_episodes(tmp_path / "same.npz"), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_calibrate_cli_from_a_recorded_dataset_equals_calibration_from_the_same_arrays_as_npz(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = tmp_path / "pusht_ds"
    assert cli_main(["record-demos", "--task", "pusht", "--episodes", "3", "--seed", "1000", "--format", "lerobot",
                     "--out", str(ds), "--no-progress"]) == 0
    assert is_lerobot_dataset(ds)
    npz = save_episodes_npz(tmp_path / "same.npz", load_episodes(ds))
    assert cli_main(["calibrate", str(ds), "--out", str(tmp_path / "from_ds.json"), "--name", "c",
                     "--beta", "0.5"]) == 0
    assert cli_main(["calibrate", str(npz), "--out", str(tmp_path / "from_npz.json"), "--name", "c",
                     "--beta", "0.5", "--state-key", "observation.state"]) == 0
    from_ds = json.loads((tmp_path / "from_ds.json").read_text())
    assert from_ds["state_key"] == "observation.state"  # the default for a dataset whose state is the action's shape
    assert from_ds == json.loads((tmp_path / "from_npz.json").read_text())
    # --state-key '' opts out of the default.
    assert cli_main(["calibrate", str(ds), "--out", str(tmp_path / "nostate.json"), "--state-key", ""]) == 0
    assert json.loads((tmp_path / "nostate.json").read_text())["state_key"] is None
    # The REST body helper takes the folder too.
    body = calibration_payload("pusht", ds, alpha=0.05, beta=0.05)
    for a, b in zip(body["episodes"], load_episodes(npz), strict=True):
        np.testing.assert_array_equal(a, b)
    capsys.readouterr()


def test_bad_dataset_inputs_give_a_clear_error_not_a_traceback(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli_main(["calibrate", str(empty), "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "not a LeRobotDataset" in err and "Traceback" not in err

    no_action = tmp_path / "no_action"
    (no_action / "meta").mkdir(parents=True)
    (no_action / "meta" / "info.json").write_text(json.dumps(
        {"codebase_version": "v3.0", "fps": 10,
         "features": {"observation.state": {"dtype": "float32", "shape": [2], "names": None}}}))
    assert cli_main(["calibrate", str(no_action), "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "no 'action' feature" in err and "Traceback" not in err

    broken = tmp_path / "broken"
    (broken / "meta").mkdir(parents=True)
    (broken / "meta" / "info.json").write_text("{not json")
    assert cli_main(["calibrate", str(broken), "--out", str(tmp_path / "c.json")]) == 2
    assert "meta/info.json" in capsys.readouterr().err

    assert not (tmp_path / "c.json").exists()
    assert cli_main(["record-demos", "--episodes", "1", "--cameras", "--out", str(tmp_path / "d.npz"),
                     "--no-progress"]) == 2
    assert "LeRobotDataset" in capsys.readouterr().err
    # A bad --out is refused before anything is recorded.
    assert cli_main(["record-demos", "--episodes", "1", "--out", str(tmp_path / "folder"), "--no-progress"]) == 2
    assert "--format lerobot" in capsys.readouterr().err
    assert cli_main(["record-demos", "--episodes", "1", "--format", "lerobot", "--out", str(tmp_path / "d.npz"),
                     "--no-progress"]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert not (tmp_path / "folder").exists() and not (tmp_path / "d.npz").exists()
