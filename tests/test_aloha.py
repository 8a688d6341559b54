"""ALOHA SimTask (clients/aloha.py), robot profile (clients/robot_profile.py) and the scripted
expert (sim_server/policies/aloha_expert.py), on the real gym-aloha envs with rendering off."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
from gym_aloha.constants import ASSETS_DIR, START_ARM_POSE

from safecontract.clients.aloha import AlohaTask, sim_state_layout
from safecontract.clients.robot_profile import (
    aloha_robot_profile,
    load_robot_profile,
    write_robot_profile,
)
from safecontract.sim_server.policies.aloha_expert import ACTION_SPAN, AlohaExpert
from safecontract.sim_server.policies.base import PolicyInputError

# openpi-client 0.1.2 opens its websocket without a context manager (used by the policy-server test).
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

ARM = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
XML = {"transfer-cube": "bimanual_viperx_transfer_cube.xml", "insertion": "bimanual_viperx_insertion.xml"}


@pytest.fixture(scope="module")
def cube_task():
    task = AlohaTask("transfer-cube")
    yield task
    task.close()


@pytest.fixture(scope="module")
def insertion_task():
    task = AlohaTask("aloha-insertion")  # the SimTask factory's name form
    yield task
    task.close()


def _episode(task: AlohaTask, policy: AlohaExpert, seed: int, k: int) -> tuple[dict, np.ndarray, list[dict]]:
    """Run one episode executing k steps per chunk: (last info, (T, 14) actions, observations seen)."""
    obs = task.reset(seed)
    policy.reset(seed)
    actions, seen, info, done = [], [], {}, False
    while not done:
        seen.append({key: np.array(v, copy=True) for key, v in obs.items()})
        chunk = policy.infer(obs)
        assert chunk.shape == (policy.action_horizon, 14) and chunk.dtype == np.float64
        for a in chunk[:k]:
            obs, done, info = task.step(a)
            actions.append(a)
            if done:
                break
    return info, np.asarray(actions), seen


def _assert_no_wrist_flip(actions: np.ndarray) -> None:
    """Arm targets move < 0.15 rad per step (measured max over seeds 0-49: 0.104 TransferCube, 0.073
    Insertion); a wrist-singularity roll flip, which the planner's in-plane keyframes avoid, made
    0.34-0.40 rad steps and drove forearm_roll / wrist_rotate to +-pi."""
    arm = [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]
    assert np.abs(np.diff(actions[:, arm], axis=0)).max() < 0.15
    assert np.abs(actions[:, [3, 5, 10, 12]]).max() < 2.0


def _mjcf_limits(task: str) -> tuple[np.ndarray, np.ndarray]:
    """Independent read of the 12 arm joint ranges (gripper slots left NaN)."""
    model = mujoco.MjModel.from_xml_path(str(ASSETS_DIR / XML[task]))
    lo, hi = np.full(14, np.nan), np.full(14, np.nan)
    for s, side in enumerate(("left", "right")):
        for j, name in enumerate(ARM):
            lo[7 * s + j], hi[7 * s + j] = model.joint(f"vx300s_{side}/{name}").range
    return lo, hi


def test_state_key_holds_the_joint_positions_in_action_units(cube_task: AlohaTask) -> None:
    # obs[state_key] (qpos: rad + normalised gripper) commanded as an action keeps the arms still,
    # so a hold at the observed state is a hold, not a jump; the same for the static profile.
    from safecontract.clients.robot_profile import robot_profile_for

    prof = cube_task.robot_profile()
    assert prof["state_key"] == "observation.state"
    assert robot_profile_for("aloha-transfer-cube")["state_key"] == prof["state_key"]
    obs = cube_task.reset(2)
    here = np.array(obs[prof["state_key"]], dtype=np.float64)
    assert here.shape == (14,)
    assert np.all(here >= np.asarray(prof["lower"])) and np.all(here <= np.asarray(prof["upper"]))
    for _ in range(25):
        obs, _, _ = cube_task.step(here)
    moved = np.abs(np.asarray(obs[prof["state_key"]]) - here)
    assert moved[[0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]].max() < 0.02  # rad
    assert moved[[6, 13]].max() < 0.05  # normalised gripper


def test_transfer_cube_expert_succeeds_within_profile(cube_task: AlohaTask) -> None:
    policy = AlohaExpert("transfer-cube", action_horizon=10)
    info, actions, _ = _episode(cube_task, policy, seed=3, k=10)
    assert info["success"] and info["reward"] == 4.0
    assert 150 < info["steps"] < 300  # the schedule's handover happens at ~190
    prof = cube_task.robot_profile()
    lo, hi = np.asarray(prof["lower"]), np.asarray(prof["upper"])
    assert np.all(actions >= lo) and np.all(actions <= hi)
    # The metadata span (measured over seeds 0-49) covers this episode and lies inside the profile.
    span_lo, span_hi = (np.asarray(v) for v in ACTION_SPAN["transfer-cube"])
    assert np.all(actions >= span_lo) and np.all(actions <= span_hi)
    assert np.all(span_lo >= lo) and np.all(span_hi <= hi)
    _assert_no_wrist_flip(actions)
    # The expert really moves (not a hold): arm joints travel, both grippers open and close.
    assert np.ptp(actions[:, 8]) > 0.5
    assert actions[:, [6, 13]].min() == 0.0 and actions[:, [6, 13]].max() == 1.0


def test_insertion_expert_succeeds_with_partial_chunks(insertion_task: AlohaTask) -> None:
    # H=20 but only K=10 executed per chunk (openpi's ActionChunkBroker): the expert stays on its
    # schedule through sim_state's step, and the closed-loop insertion phase still succeeds.
    # task="auto" (the default): the task comes from the sim_state length (15 -> Insertion).
    policy = AlohaExpert(action_horizon=20)
    assert policy.metadata["task"] == "auto"
    info, actions, _ = _episode(insertion_task, policy, seed=11, k=10)
    assert info["success"] and info["steps"] < 300
    prof = insertion_task.robot_profile()
    assert np.all(actions >= np.asarray(prof["lower"])) and np.all(actions <= np.asarray(prof["upper"]))
    _assert_no_wrist_flip(actions)


def test_expert_depends_only_on_the_observation_stream(cube_task: AlohaTask) -> None:
    # What a policy server would see: the recorded observations replayed into a fresh expert give
    # the very same chunks (no state shared with the env).
    first = AlohaExpert("transfer-cube", action_horizon=10)
    _, actions, seen = _episode(cube_task, first, seed=5, k=10)
    fresh = AlohaExpert("transfer-cube", action_horizon=10)
    fresh.reset(5)
    replay = np.concatenate([fresh.infer(o) for o in seen])[: len(actions)]
    np.testing.assert_array_equal(replay, actions)


def test_one_seeded_reset_and_same_seed_same_state(cube_task: AlohaTask) -> None:
    inner = cube_task.env.unwrapped._env  # the dm_control environment gym wraps
    calls = []
    original = inner.reset

    def counting_reset(*a, **kw):
        calls.append(1)
        return original(*a, **kw)

    inner.reset = counting_reset
    try:
        n0 = cube_task.reset_count
        a = cube_task.reset(123)
        qpos_a = cube_task.physics.data.qpos.copy()
        assert len(calls) == 1 and cube_task.reset_count == n0 + 1
        cube_task.step(np.asarray(cube_task.robot_profile()["start_pose"]))
        b = cube_task.reset(123)
        assert len(calls) == 2
        np.testing.assert_array_equal(cube_task.physics.data.qpos, qpos_a)
        np.testing.assert_array_equal(a["observation.state"], b["observation.state"])
        np.testing.assert_array_equal(a["sim_state"], b["sim_state"])
        c = cube_task.reset(124)
        assert not np.allclose(c["sim_state"][1:3], a["sim_state"][1:3])  # another box position
    finally:
        del inner.reset  # back to the class method


def test_wire_observation_layout(insertion_task: AlohaTask) -> None:
    from safecontract.clients.tasks import SimTask
    from safecontract.sim_server.policies.base import ChunkPolicy

    assert isinstance(insertion_task, SimTask) and isinstance(AlohaExpert(), ChunkPolicy)
    assert insertion_task.name == "aloha-insertion" and insertion_task.max_steps == 300
    obs = insertion_task.reset(0)
    assert sorted(obs) == ["observation.state", "sim_state"]  # rendering off: no image
    state, ss = obs["observation.state"], obs["sim_state"]
    assert state.shape == (14,) and state.dtype == np.float64
    assert ss.shape == (15,) and len(sim_state_layout("insertion")) == 15
    assert ss[0] == 0.0
    # sim_state = [step, peg qpos, socket qpos] straight from physics.
    np.testing.assert_array_equal(ss[1:], insertion_task.physics.data.qpos[16:30])
    obs, done, info = insertion_task.step(np.asarray(insertion_task.robot_profile()["start_pose"]))
    assert obs["sim_state"][0] == 1.0 and info["steps"] == 1 and not done
    assert set(info) >= {"success", "reward", "steps", "truncated"}


def test_robot_profile_equals_mjcf_and_contains_start_pose(cube_task: AlohaTask, tmp_path) -> None:
    for task in ("transfer-cube", "insertion"):
        prof = aloha_robot_profile(task)
        lo, hi = _mjcf_limits(task)
        arm = ~np.isnan(lo)
        assert prof["source"] == "mjcf" and prof["name"] == f"aloha-{task}"
        np.testing.assert_array_equal(np.asarray(prof["lower"])[arm], lo[arm])
        np.testing.assert_array_equal(np.asarray(prof["upper"])[arm], hi[arm])
        assert [prof["lower"][i] for i in (6, 13)] == [0.0, 0.0]
        assert [prof["upper"][i] for i in (6, 13)] == [1.0, 1.0]
        assert prof["joint_names"][:7] == ["left_waist", "left_shoulder", "left_elbow", "left_forearm_roll",
                                           "left_wrist_angle", "left_wrist_rotate", "left_gripper"]
        assert prof["joint_names"][7:] == [n.replace("left", "right") for n in prof["joint_names"][:7]]
    # The env's own compiled model gives the same profile.
    assert cube_task.robot_profile() == aloha_robot_profile("transfer-cube")
    prof = cube_task.robot_profile()
    lo, hi = np.asarray(prof["lower"]), np.asarray(prof["upper"])
    start = cube_task.reset(0)["observation.state"]
    assert np.all(start >= lo) and np.all(start <= hi)
    start_cmd = np.array([*START_ARM_POSE[0:6], 0.1, *START_ARM_POSE[8:14], 0.1])
    assert np.all(start_cmd >= lo) and np.all(start_cmd <= hi)
    # The effective gripper range is the finger ctrlrange mapped back through gym-aloha's normalisation.
    eff = prof["gripper"]["effective_range"]
    assert eff == pytest.approx([(0.021 - 0.01844) / (0.058 - 0.01844), (0.057 - 0.01844) / (0.058 - 0.01844)])
    path = tmp_path / "aloha_profile.json"
    written = write_robot_profile(path, "transfer-cube")
    assert load_robot_profile(path) == written == json.loads(json.dumps(prof))


def test_declared_action_space_is_not_used(cube_task: AlohaTask) -> None:
    declared = cube_task.env.action_space
    assert np.all(declared.low == -1.0) and np.all(declared.high == 1.0)  # gym-aloha's wrong box
    prof = cube_task.robot_profile()
    lo, hi = np.asarray(prof["lower"]), np.asarray(prof["upper"])
    assert hi[2] > 1.5 and lo[1] < -1.8  # elbow / shoulder reach far outside [-1, 1]
    assert START_ARM_POSE[2] > declared.high[2]  # the start pose itself is outside the declared box
    cube_task.reset(0)
    action = np.asarray(prof["start_pose"], dtype=np.float64)
    action[2] = 1.5  # left elbow target outside [-1, 1], inside the MJCF range
    cube_task.step(action)
    assert cube_task.physics.data.ctrl[2] == pytest.approx(1.5)  # sent unclipped


def test_rendering_off_skips_the_cameras_and_patch_is_reversible(cube_task: AlohaTask) -> None:
    physics = cube_task.physics
    renders = []
    original = physics.render

    def counting_render(*a, **kw):
        renders.append(1)
        return original(*a, **kw)

    physics.render = counting_render
    try:
        cube_task.reset(0)
        for _ in range(3):
            cube_task.step(np.asarray(cube_task.robot_profile()["start_pose"]))
    finally:
        del physics.render
    assert renders == []
    assert "get_observation" in vars(cube_task._task_obj)  # the instance patch


def test_rendering_on_gives_a_shadow_free_top_image() -> None:
    from safecontract.clients.tasks import make_task

    # Through the factory, the way the runner builds it from a policy's metadata obs_keys.
    task = make_task("aloha-transfer-cube", obs_keys=["observation.state", "observation.images.top"],
                     image_size=(48, 64))
    assert isinstance(task, AlohaTask)
    try:
        assert task.render
        assert np.all(task.physics.model.light_castshadow == 0)
        img = task.reset(0)["observation.images.top"]
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 0
    finally:
        task.close()
    assert "get_observation" not in vars(task._task_obj)  # close() undid the patch


def test_render_frame_on_request_with_rendering_off(cube_task: AlohaTask) -> None:
    """The runner's camera option: one top-camera frame when asked, none on ordinary steps."""
    from safecontract.clients.tasks import camera_frame

    obs = cube_task.reset(1)
    assert "observation.images.top" not in obs  # rendering stays off for the observations
    key, frame = camera_frame(cube_task)
    assert key == "observation.images.top" and frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 0


def test_expert_metadata_and_input_errors() -> None:
    policy = AlohaExpert("insertion", action_horizon=20)
    meta = policy.metadata
    assert meta["policy"] == "aloha-expert" and meta["task"] == "insertion" and meta["kind"] == "scripted"
    assert meta["action_dim"] == 14 and meta["action_horizon"] == 20
    assert meta["obs_keys"] == ["observation.state", "sim_state"]
    assert meta["joint_names"] == aloha_robot_profile("insertion")["joint_names"]
    json.dumps(meta)  # JSON-safe (it is the openpi metadata frame)
    state = np.zeros(14)
    with pytest.raises(PolicyInputError, match="sim_state"):
        policy.infer({"observation.state": state})
    with pytest.raises(PolicyInputError, match="15 values"):
        policy.infer({"observation.state": state, "sim_state": np.zeros(8)})  # a TransferCube sim_state
    with pytest.raises(PolicyInputError, match="non-finite"):
        policy.infer({"observation.state": np.full(14, np.nan), "sim_state": np.zeros(15)})
    with pytest.raises(PolicyInputError, match="14 values"):
        policy.infer({"observation.state": np.zeros(7), "sim_state": np.zeros(15)})
    with pytest.raises(PolicyInputError, match=r"8 .TransferCube. or 15"):
        AlohaExpert("auto").infer({"observation.state": state, "sim_state": np.zeros(9)})
    with pytest.raises(ValueError):
        AlohaExpert("stack-blocks")
    with pytest.raises(ValueError):
        AlohaTask("stack-blocks")


def test_expert_through_the_policy_server_matches_in_process(cube_task: AlohaTask) -> None:
    # The real openpi client: one connection per episode, ActionChunkBroker executing K=10 of H=20.
    from openpi_client.action_chunk_broker import ActionChunkBroker
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from safecontract.sim_server.policy_server import PolicyServerThread

    seed, horizon, k = 8, 20, 10
    info_local, actions_local, _ = _episode(cube_task, AlohaExpert(action_horizon=horizon), seed, k)
    with PolicyServerThread(AlohaExpert(action_horizon=horizon)) as srv:
        client = WebsocketClientPolicy("127.0.0.1", srv.port)
        assert client.get_server_metadata()["policy"] == "aloha-expert"
        broker = ActionChunkBroker(client, action_horizon=k)
        obs = dict(cube_task.reset(seed), reset=True, seed=seed)
        actions, done, info = [], False, {}
        while not done:
            a = np.asarray(broker.infer(obs)["actions"])
            obs, done, info = cube_task.step(a)
            actions.append(a)
    assert info["success"] and info_local["success"]
    np.testing.assert_array_equal(np.asarray(actions), actions_local)
