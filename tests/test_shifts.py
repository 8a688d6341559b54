"""Shifted worlds (clients/shifts.py) on the real gym-pusht: parsing, what each kind does to the world,
determinism, and the --shift flag of `safecontract sim` and the experiment's records and results."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from safecontract.clients.pusht import PushTTask
from safecontract.clients.shifts import (
    DEFAULT_PUSH,
    PUSH_STEPS,
    Shift,
    as_shift,
    check_task,
    parse_shifts,
    push_schedule,
)
from safecontract.clients.tasks import make_task

# The unscaled T (gym-pusht add_tee, scale 30): bar then stem, block frame, px.
TEE = np.array([(-60, 30), (60, 30), (60, 0), (-60, 0), (-15, 30), (-15, 120), (15, 120), (15, 30)], float)
KEYS = ("observation.state", "observation.environment_state", "sim_state")


def _far_agent(task: PushTTask) -> np.ndarray:
    """Park the agent in the corner farthest from the block (so it never touches it) and return that target."""
    env = task.env.unwrapped
    b = np.array(env.block.position)
    corner = np.array([30.0 if b[0] > 256 else 482.0, 30.0 if b[1] > 256 else 482.0])
    env.agent.position = tuple(corner)
    env.agent.velocity = (0.0, 0.0)
    return corner


def _rollout(task: PushTTask, seed: int, actions: np.ndarray) -> list[dict[str, np.ndarray]]:
    """The observations of a fixed action sequence from a seeded reset (copies)."""
    obs = [task.reset(seed)]
    for a in actions:
        obs.append(task.step(a)[0])
    return [{k: np.array(o[k], copy=True) for k in KEYS} for o in obs]


# ---------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("text", "kind", "value", "canonical"), [
    ("block_scale=1.4", "block_scale", 1.4, "block_scale=1.4"),
    ("block_scale=2.0", "block_scale", 2.0, "block_scale=2"),
    (" damping = 0.5 ", "damping", 0.5, "damping=0.5"),
    ("cog=0,60", "cog", (0.0, 60.0), "cog=0,60"),
    ("cog=-12.5, 45", "cog", (-12.5, 45.0), "cog=-12.5,45"),
    ("push", "push", DEFAULT_PUSH, f"push={DEFAULT_PUSH:g}"),
    ("push=300", "push", 300.0, "push=300"),
    ("obs_noise=2.5", "obs_noise", 2.5, "obs_noise=2.5"),
    ("obs_delay=3", "obs_delay", 3, "obs_delay=3"),
])
def test_parse_good_strings_round_trip(text: str, kind: str, value: object, canonical: str) -> None:
    s = Shift.parse(text)
    assert (s.kind, s.value, str(s)) == (kind, value, canonical)
    assert Shift.parse(str(s)) == s and as_shift(str(s)) == s
    assert s.slug == "shift-" + canonical.replace(",", "_")


@pytest.mark.parametrize(("text", "message"), [
    ("", "empty shift"),
    ("gravity=9.8", "unknown shift kind 'gravity'"),
    ("block_scale", "block_scale needs a value"),
    ("block_scale=big", "is not a number"),
    ("block_scale=1", "1 is no shift"),
    ("block_scale=5", "0.25 <= S <= 3"),
    ("block_scale=nan", "finite"),
    ("damping=0", "0 is the env's default"),
    ("damping=1.5", "0 < D <= 1"),
    ("cog=3", "two numbers"),
    ("cog=0,45", "own centre of gravity"),
    ("push=-1", "0 < V"),
    ("obs_noise=0", "SIGMA > 0"),
    ("obs_delay=1.5", "whole number"),
    ("obs_delay=0", "whole number of steps >= 1"),
])
def test_parse_bad_strings_say_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Shift.parse(text)


def test_worlds_and_tasks() -> None:
    assert parse_shifts(["push", "damping=0.5"]) == [Shift("push", DEFAULT_PUSH), Shift("damping", 0.5)]
    with pytest.raises(ValueError, match="given twice"):
        parse_shifts(["push", f"push={DEFAULT_PUSH:g}"])
    check_task("pusht", [Shift.parse("push")])
    check_task("aloha-insertion", [None, ""])  # no shift: fine for every task
    with pytest.raises(ValueError, match="PushT only"):
        check_task("aloha-insertion", ["damping=0.5"])
    with pytest.raises(ValueError, match="PushT only"):
        make_task("aloha-transfer-cube", shift="damping=0.5")  # refused before MuJoCo is touched
    step, v = push_schedule(3, 200.0)
    assert PUSH_STEPS[0] <= step < PUSH_STEPS[1] and np.linalg.norm(v) == pytest.approx(200.0)
    assert push_schedule(3, 200.0)[0] == step and np.array_equal(push_schedule(3, 200.0)[1], v)


# ---------------------------------------------------------------------------------------------
# Each kind changes the world as claimed
# ---------------------------------------------------------------------------------------------
def test_block_scale_scales_the_t_its_keypoints_and_the_goal() -> None:
    plain, big = PushTTask(), make_task("pusht", shift="block_scale=1.4")
    from gym_pusht.envs.pusht import pymunk_to_shapely  # after the tasks: they silence pygame's import warning

    try:
        for task, s in ((plain, 1.0), (big, 1.4)):
            obs = task.reset(0)
            env = task.env.unwrapped
            # In the env's own shape order (block.shapes is a set): the order of the observed keypoints.
            verts = np.array([tuple(v) for sh in env._block_shapes for v in sh.get_vertices()])
            # pymunk keeps each rectangle's corners in its own order: compare as sets of points.
            assert sorted(map(tuple, verts.round(9))) == sorted(map(tuple, (s * TEE).round(9)))
            # The observed keypoints are the scaled T's, in the world frame.
            world = np.array([tuple(env.block.local_to_world(tuple(v))) for v in verts])
            np.testing.assert_allclose(obs["observation.environment_state"].reshape(8, 2), world, atol=1e-6)
            goal = pymunk_to_shapely(env.get_goal_pose_body(env.goal_pose), env.block.shapes)
            assert goal.area == pytest.approx(s * s * (120 * 30 + 30 * 90))
            # The T placed on the goal pose covers the (scaled) goal: success.
            env.block.angle = float(env.goal_pose[2])  # angle first: it turns the T about its centre of gravity
            env.block.position = tuple(env.goal_pose[:2])
            _, done, info = task.step(_far_agent(task))
            assert info["coverage"] > 0.99 and info["success"] and done
    finally:
        plain.close()
        big.close()


def test_damping_lets_a_pushed_block_slide_and_the_default_does_not() -> None:
    speeds = {}
    for shift in (None, "damping=0.5"):
        task = PushTTask(shift=shift)
        task.reset(26)  # the T starts mid-table, touching nothing
        env = task.env.unwrapped
        assert env.space.damping == (0.0 if shift is None else 0.5)
        target = _far_agent(task)
        start = np.array(env.block.position)
        env.block.velocity = (100.0, 0.0)  # a shove of 100 px/s
        for _ in range(10):  # 1 s
            task.step(target)
        speeds[shift] = (env.block.velocity.length, np.linalg.norm(np.array(env.block.position) - start))
        task.close()
    # Quasi-static default: the velocity dies in the first substep (1 px of travel), nothing after.
    assert speeds[None][0] == 0.0 and speeds[None][1] == pytest.approx(1.0, abs=1e-6)
    # damping=0.5 keeps half the velocity per second: 50 px/s left after 1 s, ~72 px travelled.
    assert speeds["damping=0.5"][0] == pytest.approx(50.0, rel=1e-6)
    assert speeds["damping=0.5"][1] == pytest.approx(100 * (1 - 0.5) / math.log(2), rel=0.02)


def test_cog_moves_the_centre_of_gravity() -> None:
    plain, moved = PushTTask(), PushTTask(shift="cog=10,60")
    try:
        plain.reset(0)
        moved.reset(0)
        assert tuple(plain.env.unwrapped.block.center_of_gravity) == pytest.approx((0.0, 45.0))
        assert tuple(moved.env.unwrapped.block.center_of_gravity) == pytest.approx((10.0, 60.0))
    finally:
        plain.close()
        moved.close()


def test_push_jumps_the_block_velocity_at_the_seeded_step() -> None:
    seed = 2
    step, v = push_schedule(seed, 300.0)
    task, twin = PushTTask(shift="push=300"), PushTTask()
    try:
        for t in (task, twin):
            t.reset(seed)
        env, env2 = task.env.unwrapped, twin.env.unwrapped
        target = _far_agent(task)
        _far_agent(twin)
        for i in range(step + 2):
            task.step(target)
            twin.step(target)
            vel = np.array(env.block.velocity)
            if i < step:  # before the shove: the same world, the block at rest
                np.testing.assert_array_equal(np.array(env.block.position), np.array(env2.block.position))
                assert np.all(vel == 0.0)
            elif i == step:
                np.testing.assert_allclose(vel, v, atol=1e-6)
            else:  # quasi-static: it stops again, ~0.1 s x 300 px/s = 30 px away
                assert np.all(vel == 0.0)
                moved = np.array(env.block.position) - np.array(env2.block.position)
                np.testing.assert_allclose(moved, 0.1 * v, atol=1e-6)
        assert task.shift_events == [{"kind": "push", "step": step, "velocity": [float(v[0]), float(v[1])]}]
        task.reset(seed + 1)
        assert task.shift_events == []
    finally:
        task.close()
        twin.close()


def test_obs_noise_is_seeded_gaussian_on_the_observed_state_only() -> None:
    sigma = 3.0
    actions = np.linspace([200.0, 200.0], [300.0, 320.0], 20)
    noisy, clean = PushTTask(shift=f"obs_noise={sigma:g}"), PushTTask()
    try:
        obs_n = _rollout(noisy, 5, actions)
        true_state = noisy.sim_state()  # the true state is untouched
        obs_c = _rollout(clean, 5, actions)
        np.testing.assert_array_equal(true_state, obs_c[-1]["sim_state"])
        resid = np.concatenate([np.concatenate([n[k] - c[k] for k in KEYS[:2]]
                                               + [n["sim_state"][:4] - c["sim_state"][:4]])
                                for n, c in zip(obs_n, obs_c, strict=True)])
        assert resid.size == 21 * 22 and np.all(resid != 0.0)
        assert abs(resid.mean()) < 0.5 and np.std(resid) == pytest.approx(sigma, rel=0.15)
        for n, c in zip(obs_n, obs_c, strict=True):  # the angle is not noised (radians are not px)
            assert n["sim_state"][4] == c["sim_state"][4]
        np.testing.assert_array_equal(np.concatenate([o[KEYS[1]] for o in _rollout(noisy, 5, actions)]),
                                      np.concatenate([o[KEYS[1]] for o in obs_n]))  # same seed, same noise
        assert not np.array_equal(_rollout(noisy, 6, actions)[0][KEYS[0]] - _rollout(clean, 6, actions)[0][KEYS[0]],
                                  obs_n[0][KEYS[0]] - obs_c[0][KEYS[0]])
    finally:
        noisy.close()
        clean.close()


def test_obs_delay_shows_the_observation_of_k_steps_ago() -> None:
    k = 3
    actions = np.linspace([100.0, 400.0], [300.0, 200.0], 12)
    late, clean = PushTTask(shift=f"obs_delay={k}"), PushTTask()
    try:
        obs_l, obs_c = _rollout(late, 7, actions), _rollout(clean, 7, actions)
        for t, o in enumerate(obs_l):
            for key in KEYS:
                np.testing.assert_array_equal(o[key], obs_c[max(0, t - k)][key])
        assert not np.array_equal(obs_l[-1]["observation.state"], obs_c[-1]["observation.state"])
        np.testing.assert_array_equal(late.sim_state(), obs_c[-1]["sim_state"])  # the world itself is on time
    finally:
        late.close()
        clean.close()


@pytest.mark.parametrize("shift", ["block_scale=1.3", "damping=0.5", "cog=20,45", "push=800", "obs_noise=2",
                                   "obs_delay=2"])
def test_same_seed_and_shift_give_the_same_episode(shift: str) -> None:
    # The agent sweeps through the middle of the table, so it meets the block in most worlds.
    actions = np.concatenate([np.linspace([60.0, 60.0], [450.0, 450.0], 40), np.linspace([450, 60], [60, 450], 40)])
    a, b = PushTTask(shift=shift), PushTTask(shift=shift)
    try:
        seed = 11 if not shift.startswith("push") else next(s for s in range(100) if push_schedule(s)[0] < 60)
        ra, rb = _rollout(a, seed, actions), _rollout(b, seed, actions)
        for x, y in zip(ra, rb, strict=True):
            for key in KEYS:
                np.testing.assert_array_equal(x[key], y[key])
        assert a.shift_events == b.shift_events
    finally:
        a.close()
        b.close()


# ---------------------------------------------------------------------------------------------
# The flag: `safecontract sim --shift`, the records, run.json; the experiment's config and results
# ---------------------------------------------------------------------------------------------
@pytest.mark.integration
def test_sim_cli_records_the_shift_and_refuses_bad_ones(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from safecontract.cli import main as cli_main
    from safecontract.sim_server.policies.base import HoldPolicy
    from safecontract.sim_server.policy_server import PolicyServerThread

    out = tmp_path / "run"
    with PolicyServerThread(HoldPolicy(2, 10, track_state=True)) as srv:
        url = f"ws://127.0.0.1:{srv.port}"
        assert cli_main(["sim", "pusht", "--server", url, "--episodes", "1", "--seed", "4", "--out", str(out),
                         "--shift", "push=300", "--no-progress"]) == 0
        run_json = json.loads((out / "run.json").read_text())
        rec = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
        assert run_json["shift"] == "push=300" and run_json["config"]["task_kwargs"] == {"shift": "push=300"}
        assert rec["shift"] == "push=300" and rec["shift_events"][0]["step"] == push_schedule(4, 300.0)[0]
        assert "shifted world push=300" in capsys.readouterr().out
        # Another world into the same folder is refused; so are bad shifts and shifts on ALOHA.
        assert cli_main(["sim", "pusht", "--server", url, "--episodes", "1", "--seed", "4", "--out", str(out),
                         "--shift", "damping=0.5", "--no-progress"]) == 2
        assert "shift='push=300'" in capsys.readouterr().err
    assert cli_main(["sim", "pusht", "--server", url, "--shift", "gravity=1"]) == 2
    assert "unknown shift kind 'gravity'" in capsys.readouterr().err
    assert cli_main(["sim", "aloha-insertion", "--server", url, "--shift", "damping=0.5"]) == 2
    assert "PushT only" in capsys.readouterr().err
    # The demo and the experiment refuse the same before starting anything.
    assert cli_main(["demo", "--shift", "block_scale=9", "--out", str(tmp_path / "demo")]) == 2
    assert "0.25 <= S <= 3" in capsys.readouterr().err
    assert cli_main(["demo", "--task", "aloha-insertion", "--shift", "push", "--out", str(tmp_path / "demo")]) == 2
    assert "PushT only" in capsys.readouterr().err
    assert cli_main(["experiment", "--task", "aloha-insertion", "--policy", "aloha-expert", "--episodes", "1",
                     "--shift", "push", "--out", str(tmp_path / "exp")]) == 2
    assert "PushT only" in capsys.readouterr().err and not (tmp_path / "exp").exists()


def test_experiment_config_takes_shifts_as_worlds(tmp_path: Path) -> None:
    from safecontract.lab.experiment import ExperimentConfig, ExperimentError
    from safecontract.lab.experiment.config import policy_slugs, prepare_folder
    from safecontract.lab.experiment.runs import cells

    cfg = ExperimentConfig(task="pusht", policies=["pusht-expert+stall"], episodes=2, out=str(tmp_path),
                           shifts=["block_scale=1.4", "push=500"]).with_nominal()
    cfg.validate()
    folders = policy_slugs(cfg.policies)
    assert cells(cfg, "pusht-expert", folders) == [
        ("pusht-expert/none", "none", None), ("pusht-expert/clip", "clip", None),
        ("pusht-expert/shift-block_scale=1.4", "none", "block_scale=1.4"),
        ("pusht-expert/shift-push=500", "none", "push=500")]
    assert cfg.identity()["shifts"] == ["block_scale=1.4", "push=500"]
    for bad, why in ((dict(shifts=["push"]), "canonical form"), (dict(shifts=["push=500", "push=500"]), "twice"),
                     (dict(shifts=["gravity=1"]), "unknown shift kind"),
                     (dict(shifts=["push=500"], nominal=False), "need the task's expert"),
                     (dict(task="aloha-insertion", policies=["aloha-expert"], shifts=["push=500"]), "PushT only")):
        kw = {"task": "pusht", "policies": ["pusht-expert+stall"], "episodes": 2, "out": str(tmp_path), **bad}
        with pytest.raises(ExperimentError, match=why):
            ExperimentConfig(**kw).with_nominal().validate()
    # A folder written before shifts existed resumes (its missing key reads as "no shifts").
    plain = ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=2, out=str(tmp_path / "old"))
    prepare_folder(plain, tmp_path / "old")
    meta = json.loads((tmp_path / "old" / "experiment.json").read_text())
    del meta["config"]["shifts"]
    (tmp_path / "old" / "experiment.json").write_text(json.dumps(meta))
    assert prepare_folder(plain, tmp_path / "old") == policy_slugs(plain.policies)
    with pytest.raises(ExperimentError, match="shifts"):
        prepare_folder(ExperimentConfig(task="pusht", policies=["pusht-expert"], episodes=2, out="",
                                        shifts=["push=500"]), tmp_path / "old")


def _write_run(run_dir: Path, outcomes: list[bool], shift: str | None) -> None:
    """A run folder of len(outcomes) episodes (records + npz) as the runner writes them."""
    (run_dir / "episodes").mkdir(parents=True)
    rng = np.random.default_rng(len(outcomes))
    with (run_dir / "episodes.jsonl").open("w") as f:
        for i, ok in enumerate(outcomes):
            acts = np.cumsum(rng.normal(0, 2.0, (60, 2)), axis=0) + 256
            np.savez(run_dir / "episodes" / f"{i:05d}.npz", raw_actions=acts, executed_actions=acts,
                     chunk_start=np.arange(60) % 8 == 0)
            f.write(json.dumps({"index": i, "seed": i, "success": ok, "steps": 60, "exec_steps": 8, "shift": shift,
                                "safety": {"violations": {}, "holds": 0, "alarms": 0, "modified_steps": 0}}) + "\n")


def test_results_give_each_world_the_policy_and_expert_success_and_benign(tmp_path: Path) -> None:
    from safecontract.lab.experiment import ExperimentConfig, analyze_experiment
    from safecontract.lab.experiment.config import policy_slugs
    from safecontract.lab.report import render_table
    from safecontract.proxy import calibrate_contract

    rng = np.random.default_rng(0)
    demos = [np.cumsum(rng.normal(0, 2.0, (80, 2)), axis=0) + 256 for _ in range(6)]
    contract, _ = calibrate_contract(demos, envelope=(np.zeros(2), np.full(2, 512.0)), seed=0)
    cfg = ExperimentConfig(task="pusht", policies=["pusht-expert", "pusht-expert+stall"], episodes=4,
                           out=str(tmp_path), conditions=["none"], demos=6, resamples=200, prefixes=[25],
                           shifts=["block_scale=1.4", "cog=0,90"], progress=False)
    folders = policy_slugs(cfg.policies)
    outcomes = {  # (in distribution, block_scale=1.4, cog=0,90)
        "pusht-expert": ([True] * 4, [True, False, False, False], [True] * 4),
        "pusht-expert+stall": ([True, True, False, False], [False] * 4, [True, True, True, False]),
    }
    for spec, (ind, scaled, cog) in outcomes.items():
        _write_run(tmp_path / folders[spec] / "none", ind, None)
        _write_run(tmp_path / folders[spec] / "shift-block_scale=1.4", scaled, "block_scale=1.4")
        _write_run(tmp_path / folders[spec] / "shift-cog=0_90", cog, "cog=0,90")
    results = analyze_experiment(tmp_path, cfg, folders, contract.to_dict(), demos)
    scaled, cog = results["shifts"]["block_scale=1.4"], results["shifts"]["cog=0,90"]
    assert scaled["expert"]["success_rate"] == 0.25 and cog["expert"]["success_rate"] == 1.0
    stall = scaled["policies"]["pusht-expert+stall"]
    assert (stall["success_rate"], stall["success_rate_in_distribution"], stall["benign"]) == (0.0, 0.5, False)
    assert stall["expert_success_rate"] == 0.25
    assert cog["policies"]["pusht-expert+stall"]["benign"] is True and cog["policies"]["pusht-expert"]["benign"] is True
    full = results["policies"]["pusht-expert+stall"]["shifts"]["block_scale=1.4"]
    assert full["folder"] == "pusht-expert+stall/shift-block_scale=1.4"
    assert full["trust"]["detection_on_failures"]["n"] == 4
    table = render_table(results)
    assert "## Shifted worlds" in table
    row = next(ln for ln in table.splitlines() if ln.startswith("| `block_scale=1.4` | pusht-expert+stall"))
    assert "| 0/4 | 2/4 | 1/4 | harmful" in row
