"""PushT task + scripted expert + in-process demos (no network)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from safecontract.cli import main as cli_main
from safecontract.clients.pusht import PushTTask
from safecontract.clients.tasks import SimTask, make_task
from safecontract.formats import load_episodes
from safecontract.lab.demos import record_demos, rollout_local, save_demos
from safecontract.sim_server.policies.pusht_expert import PushTExpert, PushTPlanner
from safecontract.sim_server.policies.pusht_physics import block_pose_from_keypoints, make_contacts


@pytest.fixture(scope="module")
def task() -> PushTTask:
    t = PushTTask()
    yield t
    t.close()


def test_task_interface_and_profile(task: PushTTask) -> None:
    assert isinstance(task, SimTask)
    assert (task.name, task.action_dim, task.max_steps) == ("pusht", 2, 300)
    assert task.robot_profile() == {"name": "pusht", "joint_names": ["x", "y"], "lower": [0.0, 0.0],
                                    "upper": [512.0, 512.0], "source": "env", "state_key": "observation.state"}
    obs = task.reset(7)
    assert obs["observation.state"].shape == (2,) and obs["observation.environment_state"].shape == (16,)
    assert obs["sim_state"].shape == (5,)
    np.testing.assert_array_equal(obs["sim_state"][:2], obs["observation.state"])
    with pytest.raises(ValueError):
        task.step(np.array([np.nan, 1.0]))
    with pytest.raises(ValueError):
        task.step(np.zeros(3))
    with pytest.raises(ValueError, match="unknown task"):
        make_task("no-such-task")


def test_state_key_holds_the_agent_position_in_action_units(task: PushTTask) -> None:
    # A hold before the first executed action answers with obs[state_key]: commanding it must keep the
    # agent where it is (same units as the action), and it must be where the env says the agent is.
    from safecontract.clients.robot_profile import robot_profile_for

    key = task.robot_profile()["state_key"]
    assert robot_profile_for("pusht") == task.robot_profile()
    obs = task.reset(5)
    here = np.array(obs[key], dtype=np.float64)
    np.testing.assert_array_equal(here, obs["sim_state"][:2])
    for _ in range(5):
        obs, _, _ = task.step(here)
    np.testing.assert_allclose(obs[key], here, atol=1e-6)
    # And a commanded target is where the agent ends up (px): action units == state units.
    target = np.clip(here + np.array([30.0, -20.0]), 20.0, 492.0)
    for _ in range(30):
        obs, _, _ = task.step(target)
    np.testing.assert_allclose(obs[key], target, atol=0.5)


def test_pixel_observations_follow_obs_keys() -> None:
    t = make_task("pusht", obs_keys=["observation.image", "observation.state"])
    try:
        obs = t.reset(0)
        assert obs["observation.image"].shape == (96, 96, 3) and obs["observation.image"].dtype == np.uint8
        assert "observation.environment_state" not in obs
    finally:
        t.close()


def test_one_seeded_reset_per_episode_and_determinism(task: PushTTask, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict] = []
    real_reset = task.env.reset

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real_reset(*args, **kwargs)

    monkeypatch.setattr(task.env, "reset", spy)
    ep = rollout_local(task, PushTExpert(8), seed=3)
    assert ep.success
    assert calls == [{"seed": 3}]  # exactly one reset, and it was seeded
    a = task.reset(11)["sim_state"]
    b = task.reset(11)["sim_state"]
    c = task.reset(12)["sim_state"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_block_pose_from_keypoints_is_exact(task: PushTTask) -> None:
    for seed in (0, 1, 2, 5):
        obs = task.reset(seed)
        x, y, ang = block_pose_from_keypoints(obs["observation.environment_state"])
        ss = obs["sim_state"]
        assert abs(x - ss[2]) < 1e-9 and abs(y - ss[3]) < 1e-9
        assert abs((ang - ss[4] + math.pi) % (2 * math.pi) - math.pi) < 1e-9


def test_contacts_are_clear_of_the_t() -> None:
    c = make_contacts()
    assert 30 <= len(c) <= 60
    np.testing.assert_allclose(np.hypot(c[:, 2], c[:, 3]), 1.0)


def test_expert_metadata_and_chunks(task: PushTTask) -> None:
    pol = PushTExpert(action_horizon=10)
    assert pol.metadata == {"policy": "pusht-expert", "action_dim": 2, "action_horizon": 10,
                            "obs_keys": ["observation.state", "observation.environment_state"],
                            "task": "pusht", "kind": "scripted", "action_low": [0.0, 0.0],
                            "action_high": [512.0, 512.0], "joint_names": ["x", "y"]}
    obs = task.reset(4)
    chunk = pol.infer({**obs, "reset": True, "seed": 4})
    assert chunk.shape == (10, 2) and chunk.dtype == np.float64
    assert np.all((chunk >= 0) & (chunk <= 512))
    with pytest.raises(ValueError):
        pol.infer({"observation.state": np.zeros(2)})  # no block pose
    with pytest.raises(ValueError):
        PushTExpert(action_horizon=0)


@pytest.mark.parametrize("seed", [0, 6])
def test_expert_solves_fixed_seeds(task: PushTTask, seed: int) -> None:
    pol = PushTExpert(8)
    ep = rollout_local(task, pol, seed)
    assert ep.success, ep.record()
    assert ep.max_coverage is not None and ep.max_coverage > 0.95
    assert ep.steps < 300 and ep.actions.shape == (ep.steps, 2)
    # The clone is exact: every served chunk was confirmed by the next observation.
    assert pol.stats.replans_on_drift == 0
    assert 1 <= pol.stats.plans <= 15


def test_expert_with_fewer_executed_steps_than_horizon(task: PushTTask) -> None:
    """K < H: the expert finds how many served steps ran and keeps committing to its primitive."""
    pol = PushTExpert(8)
    ep = rollout_local(task, pol, seed=3, exec_steps=5)
    assert ep.success, ep.record()
    assert pol.stats.replans_on_drift == 0


def test_expert_replans_on_drift(task: PushTTask) -> None:
    pol = PushTExpert(8)
    obs = task.reset(2)
    chunk = pol.infer({**obs, "reset": True, "seed": 2})
    plans = pol.stats.plans
    # Execute something else than the served chunk (as if a proxy had held the robot).
    hold = obs["observation.state"].copy() + np.array([40.0, 0.0])
    for _ in range(len(chunk)):
        obs, _, _ = task.step(hold)
    chunk2 = pol.infer(obs)
    assert pol.stats.replans_on_drift == 1 and pol.stats.plans > plans
    assert chunk2.shape == (8, 2) and np.all(np.isfinite(chunk2))


def test_planner_prediction_matches_env(task: PushTTask) -> None:
    obs = task.reset(9)
    planner = PushTPlanner()
    ss = obs["sim_state"]
    start = np.array([ss[0], ss[1], 0.0, 0.0, ss[2], ss[3], ss[4], 0.0, 0.0, 0.0])
    actions, states = planner.plan(start)
    assert actions.shape[0] == states.shape[0] >= 3
    for a, pred in zip(actions, states, strict=False):
        obs, done, _ = task.step(a)
        ss = obs["sim_state"]
        assert np.hypot(*(ss[:2] - pred[:2])) < 1e-6
        assert np.hypot(*(ss[2:4] - pred[4:6])) < 1e-6
        if done:
            break


def test_record_demos_npz_and_json(tmp_path) -> None:
    out = tmp_path / "demos.npz"
    rc = cli_main(["record-demos", "--task", "pusht", "--episodes", "2", "--seed", "0", "--out", str(out),
                   "--no-progress"])
    assert rc == 0
    eps = load_episodes(out)  # the reader `safecontract calibrate` uses
    assert len(eps) == 2 and all(e.ndim == 2 and e.shape[1] == 2 and len(e) > 10 for e in eps)
    with np.load(out) as z:
        assert sorted(z.files) == ["episode_0000", "episode_0001"]
    # JSON flavour with per-episode metadata; the calibration reader accepts it too.
    js = tmp_path / "demos.json"
    save_demos(js, eps, [{"seed": 0}, {"seed": 1}])
    body = json.loads(js.read_text())
    assert [e["seed"] for e in body["episodes"]] == [0, 1]
    for a, b in zip(load_episodes(js), eps, strict=False):
        np.testing.assert_array_equal(a, b)


def test_record_demos_drops_failures_unless_kept(tmp_path) -> None:
    # 20 steps are far too few for PushT (the expert needs ~100): the episode fails.
    dropped = record_demos("pusht", 1, 0, tmp_path / "none.npz", progress=False, task_kw={"max_steps": 20})
    assert (dropped.attempted, dropped.successes, dropped.kept, dropped.path) == (1, 0, 0, None)
    assert not (tmp_path / "none.npz").exists()
    kept = record_demos("pusht", 1, 0, tmp_path / "kept.npz", keep_failed=True, progress=False,
                        task_kw={"max_steps": 20})
    assert kept.kept == 1 and kept.frames == 20
    assert [e.shape for e in load_episodes(tmp_path / "kept.npz")] == [(20, 2)]
    with pytest.raises(ValueError):
        save_demos(tmp_path / "x.txt", [np.zeros((3, 2))])


def test_render_frame_is_the_scene_at_the_camera_size() -> None:
    from safecontract.clients.tasks import camera_frame

    task = PushTTask(camera_size=(96, 128))
    try:
        task.reset(0)
        key, frame = camera_frame(task)
        assert key == "observation.image" and frame.shape == (96, 128, 3) and frame.dtype == np.uint8
        assert frame.std() > 5  # the T, the goal and the agent are drawn, not a blank image
        first = frame.copy()
        for _ in range(5):
            task.step(np.array([400.0, 400.0]))
        assert not np.array_equal(camera_frame(task)[1], first)  # the agent moved
    finally:
        task.close()
