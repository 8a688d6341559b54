"""`safecontract train`: tiny LeRobot policies on a tiny LeRobotDataset, resume, serve, evaluate.

The dataset is synthetic (3 random-walk episodes in PushT's shapes, written with LeRobot's own
API): training needs numbers, not good demonstrations. Evaluation runs real PushT episodes.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from safecontract.lab.train import TrainOptions, train
from safecontract.lab.train.checkpoint import STATE_FILE, load_training_state, resumable_checkpoints

torch.set_num_threads(1)

KINDS = ("diffusion", "act", "vqbet")
SERVED = {"diffusion": 4, "act": 4, "vqbet": 2}  # tiny configs' chunk lengths (configs.py, tiny=True)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("data") / "tiny_pusht"
    feats = {"observation.state": {"dtype": "float32", "shape": (2,), "names": None},
             "observation.environment_state": {"dtype": "float32", "shape": (16,), "names": None},
             "action": {"dtype": "float32", "shape": (2,), "names": None}}
    ds = LeRobotDataset.create("local/tiny_pusht", fps=10, features=feats, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for length in (30, 24, 36):
        agent = np.clip(256 + np.cumsum(rng.normal(0, 8, (length, 2)), axis=0), 0, 512).astype(np.float32)
        block = rng.uniform(100, 400, 16).astype(np.float32)
        for t in range(length):
            ds.add_frame({"observation.state": agent[t], "observation.environment_state": block + t,
                          "action": agent[min(t + 1, length - 1)], "task": "push the T"})
        ds.save_episode()
    ds.finalize()
    return root


def _opts(dataset: Path, out: Path, kind: str, steps: int, **kw: object) -> TrainOptions:
    base: dict = {"batch_size": 8, "eval_every": 0, "checkpoint_every": 3, "log_every": 1, "tiny": True,
                  "progress": False}
    base.update(kw)
    return TrainOptions(dataset=dataset, policy=kind, out=out, steps=steps, **base)


def _losses(out: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "train.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("kind", KINDS)
def test_resume_continues_exactly(kind: str, dataset: Path, tmp_path: Path) -> None:
    train(_opts(dataset, tmp_path / "straight", kind, 6))
    train(_opts(dataset, tmp_path / "resumed", kind, 3))
    assert [p.name for p in resumable_checkpoints(tmp_path / "resumed")] == ["000003"]
    result = train(_opts(dataset, tmp_path / "resumed", kind, 6, resume=True))
    assert result["step"] == 6
    assert load_training_state(tmp_path / "resumed" / "checkpoints" / "000006")["step"] == 6
    a = load_file(tmp_path / "straight" / "checkpoints" / "000006" / "model.safetensors")
    b = load_file(tmp_path / "resumed" / "checkpoints" / "000006" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert _losses(tmp_path / "straight") == _losses(tmp_path / "resumed")  # steps 4-6 included
    assert (tmp_path / "resumed" / "final").resolve().name == "000006"


def test_refuses_to_overwrite_without_resume(dataset: Path, tmp_path: Path) -> None:
    train(_opts(dataset, tmp_path, "act", 3))
    with pytest.raises(ValueError, match="--resume"):
        train(_opts(dataset, tmp_path, "act", 6))


def test_old_checkpoints_drop_their_training_state(dataset: Path, tmp_path: Path) -> None:
    train(_opts(dataset, tmp_path, "act", 9, keep_state=2))
    folders = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert folders == ["000003", "000006", "000009"]
    assert not (tmp_path / "checkpoints" / "000003" / STATE_FILE).exists()
    assert [p.name for p in resumable_checkpoints(tmp_path)] == ["000006", "000009"]


def test_decay_anneals_a_resumed_constant_run(dataset: Path, tmp_path: Path) -> None:
    # A run trained at a constant LR, resumed with --decay-steps: constant up to steps - K, then a
    # half cosine down to 0 at --steps (train.jsonl's lr is the one the next step uses).
    train(_opts(dataset, tmp_path, "act", 4, warmup_steps=0, lr=1e-3))
    train(_opts(dataset, tmp_path, "act", 10, warmup_steps=0, lr=1e-3, decay_steps=4, resume=True))
    lrs = {r["step"]: r["lr"] for r in map(json.loads, (tmp_path / "train.jsonl").read_text().splitlines())}
    assert sorted(lrs) == list(range(1, 11))
    assert all(lrs[s] == pytest.approx(1e-3) for s in range(1, 7))
    tail = [lrs[s] for s in range(6, 11)]
    assert all(a > b for a, b in itertools.pairwise(tail)) and tail[2] == pytest.approx(5e-4) and tail[-1] < 1e-12


def test_in_memory_batches_match_lerobot_getitem(dataset: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from torch.utils.data import default_collate

    from safecontract.lab.train.data import FrameBatches

    dt = {"observation.state": [-0.4, -0.3, -0.2, -0.1, 0.0], "observation.environment_state": [-0.1, 0.0],
          "action": [i / 10 for i in range(-2, 12)]}
    ds = LeRobotDataset("local/tiny_pusht", root=dataset, delta_timestamps=dt)
    idx = [0, 1, 2, 29, 30, 31, 53, 54, 89, 60]  # episode starts and ends: padding on both sides
    ref, mine = default_collate([ds[i] for i in idx]), FrameBatches(ds).batch(idx)
    for key in ("observation.state", "observation.environment_state", "action", "observation.state_is_pad",
                "observation.environment_state_is_pad", "action_is_pad", "index"):
        assert torch.equal(ref[key], mine[key]), key
    assert bool(mine["action_is_pad"].any()) and bool(mine["observation.state_is_pad"].any())


def test_obs_stride_spaces_the_history_as_the_served_path_sees_it(dataset: Path, tmp_path: Path) -> None:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from safecontract.lab.train.configs import make_policy_config
    from safecontract.lab.train.data import FrameBatches
    from safecontract.lab.train.loop import _features, _load_dataset_meta, _strided_deltas

    meta = _load_dataset_meta(dataset)
    cfg = make_policy_config("diffusion", *_features(meta), tiny=True)
    assert cfg.n_obs_steps == 2
    strided = _strided_deltas(resolve_delta_timestamps(cfg, meta), 4)
    plain = LeRobotDataset("local/tiny_pusht", root=dataset)
    ds = LeRobotDataset("local/tiny_pusht", root=dataset, delta_timestamps=strided)
    idx = [0, 2, 4, 10, 29, 30, 33, 35, 60]  # episodes start at 0, 30, 54: the history clamps to the start
    batch = FrameBatches(ds).batch(idx)
    for row, i in enumerate(idx):
        start = max(s for s in (0, 30, 54) if s <= i)
        for col, j in enumerate((max(start, i - 4), i)):
            assert torch.equal(batch["observation.state"][row, col], plain[j]["observation.state"]), (i, j)
    assert torch.equal(batch["action"], FrameBatches(LeRobotDataset(
        "local/tiny_pusht", root=dataset, delta_timestamps=resolve_delta_timestamps(cfg, meta))).batch(idx)["action"])

    out = tmp_path / "strided"
    train(_opts(dataset, out, "diffusion", 3, obs_stride=4))
    assert json.loads((out / "run.json").read_text())["options"]["obs_stride"] == 4
    with pytest.raises(ValueError, match="--obs-stride 4"):
        train(_opts(dataset, out, "diffusion", 6, resume=True))
    train(_opts(dataset, out, "diffusion", 6, resume=True, obs_stride=4))
    assert load_training_state(resumable_checkpoints(out)[-1])["step"] == 6


@pytest.mark.parametrize("kind", KINDS)
def test_checkpoint_serves_through_lerobot_policy_and_server(kind: str, dataset: Path, tmp_path: Path) -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from safecontract.sim_server.policies import make_policy
    from safecontract.sim_server.policy_server import PolicyServerThread

    train(_opts(dataset, tmp_path, kind, 3))
    policy = make_policy(str(tmp_path / "final"))  # what `safecontract policy-server --policy DIR` builds
    expected_type = "vqbet_state" if kind == "vqbet" else kind
    assert policy.metadata["lerobot_type"] == expected_type
    obs = {"observation.state": np.array([200.0, 300.0]), "observation.environment_state": np.full(16, 250.0),
           "reset": True, "seed": 1}
    with PolicyServerThread(policy) as srv:
        client = WebsocketClientPolicy(srv.url)
        meta = client.get_server_metadata()
        chunk = np.asarray(client.infer(obs)["actions"])
        client._ws.close()
    assert meta["action_horizon"] == SERVED[kind] and meta["action_dim"] == 2
    assert chunk.shape == (SERVED[kind], 2) and np.isfinite(chunk).all()
    assert np.abs(chunk).max() > 5.0  # unnormalised: env pixels, not [-1, 1]


def test_cli_trains_and_evaluates_on_pusht(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from safecontract.commands.train import main
    from safecontract.lab.train import evaluate

    out = tmp_path / "run"
    rc = main(["--dataset", str(dataset), "--policy", "act", "--out", str(out), "--steps", "2", "--tiny",
               "--batch-size", "8", "--checkpoint-every", "1", "--eval-every", "2", "--eval-episodes", "2",
               "--eval-seed", "5", "--no-progress"])
    assert rc == 0
    rec = json.loads((out / "eval.jsonl").read_text().splitlines()[-1])
    assert rec["step"] == 2 and rec["episodes"] == 2 and "error" not in rec
    assert [e["seed"] for e in rec["per_episode"]] == [5, 6]
    assert 0.0 <= rec["success_rate"] <= 1.0 and 0.0 < rec["mean_max_coverage"] <= 1.0
    assert json.loads((out / "run.json").read_text())["options"]["policy"] == "act"
    capsys.readouterr()
    assert evaluate.main([str(out / "final"), "--episodes", "2", "--seed", "5"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])  # LeRobot prints a line first
    assert again["successes"] == rec["successes"] and again["mean_max_coverage"] == rec["mean_max_coverage"]


@pytest.mark.parametrize("burst", [1, 400], ids=["one-signal", "repeated-signals"])
def test_sigterm_checkpoints_the_current_step_then_resume(burst: int, dataset: Path, tmp_path: Path) -> None:
    # burst > 1: a supervisor (or an impatient Ctrl-C) repeating the signal every 2 ms must not
    # interrupt the checkpoint the first signal is writing (found stopping a real ladder run)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "safecontract.commands.train", "--dataset", str(dataset), "--policy", "act",
           "--out", str(out), "--steps", "100000", "--tiny", "--batch-size", "8", "--checkpoint-every", "100000",
           "--eval-every", "0", "--log-every", "1", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not ((out / "train.jsonl").exists() and (out / "train.jsonl").read_text().count("\n") >= 3):
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() < deadline, "training did not start"
            time.sleep(0.2)
        for _ in range(burst):
            if proc.poll() is not None:
                break
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.002)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    # after its checkpoint the process may still meet one of the burst with the default handler
    assert proc.returncode == 130 or (burst > 1 and proc.returncode == -signal.SIGTERM), err[-2000:]
    (ckpt,) = resumable_checkpoints(out)  # no periodic checkpoint was due: this one is SIGTERM's
    stopped = load_training_state(ckpt)["step"]
    assert stopped >= 3 and int(ckpt.name) == stopped
    assert "Traceback" not in err and not list((out / "checkpoints").glob("*.tmp")), err[-2000:]
    result = train(_opts(dataset, out, "act", stopped + 2, resume=True))
    assert result["step"] == stopped + 2


def test_a_fresh_process_resumes_a_state_only_vqbet_run(dataset: Path, tmp_path: Path) -> None:
    # The resume path must register the project's "vqbet_state" type itself: nothing else in a new
    # `safecontract train --resume` process has imported it (found on the real ladder).
    out = tmp_path / "run"
    base = [sys.executable, "-m", "safecontract.commands.train", "--dataset", str(dataset), "--policy", "vqbet",
            "--out", str(out), "--tiny", "--batch-size", "8", "--eval-every", "0", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.run([*base, "--steps", "2"], check=False, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    again = subprocess.run([*base, "--steps", "4", "--resume"], check=False, env=env, capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "resuming from" in again.stderr
    assert load_training_state(resumable_checkpoints(out)[-1])["step"] == 4
