"""A scripted joint-space ALOHA expert: Cartesian keyframes + damped-least-squares IK on the MJCF.

Recipe: ``docs/design/aloha_expert.md`` (measured there at 100/100 on both tasks). In short:

* At the first observation of an episode the expert reads the object poses from ``sim_state`` and
  plans per-arm keyframes ``(t, p, R, g)``: time (env steps), tool-point position (m, world),
  gripper orientation (3x3, world) and normalised gripper command. Between keyframes the position
  and g are interpolated linearly, the orientation by slerp.
* Every step's target is turned into 6 joint angles per arm by damped-least-squares IK on a
  *private* ``MjModel``/``MjData`` of the same XML (``mj_jac`` at the tool point, a point fixed in
  ``gripper_link``; warm-started from the previous step; clipped to the MJCF joint ranges).
* TransferCube is open loop (one plan at step 0). Insertion closes the loop from step 150: the
  right hand's target is defined on the peg's leading end, placed relative to the *observed* socket
  pose at every call, with the peg's in-hand offset measured from the observation (forward
  kinematics of the observed joints + the observed peg pose) and frozen at the first call >= 150.

Observation contract (what ``safecontract.clients.aloha.AlohaTask`` sends, float64):

* ``"observation.state"``: (14,) joints ``[left 6 (rad), left g, right 6 (rad), right g]``;
* ``"sim_state"``: ``[step, object poses (x, y, z, qw, qx, qy, qz) ...]``: (8,) box for
  TransferCube, (15,) peg then socket for Insertion;
* ``"reset"`` (bool) / ``"seed"``, optional: start of an episode.

The step index comes from ``sim_state[0]``, so the expert stays on schedule when the robot executes
only K < H steps of each chunk (openpi's ActionChunkBroker) or when a proxy holds chunks. Without it
the expert counts H steps per call. All state lives in the policy object and is rebuilt from the
observation stream, so it behaves the same in-process and behind a policy server.

Actions: ``infer`` returns an (H, 14) float64 chunk of absolute joint targets (rad, inside the MJCF
``jnt_range``) and gripper commands in [0, 1] (0 closed, 1 open), gym-aloha's action layout.

Kinematics (rotations, keyframes, IK) live in ``aloha_kinematics.py``, the per-task keyframe
schedules in ``aloha_schedules.py``; this module parses observations, plans and serves chunks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.sim_server.policies.aloha_kinematics import (
    ARM_JOINTS,
    SIDES,
    ArmIK,
    Keyframe,
    interpolate,
    smoothstep,
)
from safecontract.sim_server.policies.aloha_schedules import (
    NOMINAL_TIP_OFFSET_HAND,
    R_RIGHT_PICK,
    SOCKET_HALF_LENGTH,
    SOCKET_HOLD,
    insertion_keys,
    peg_tip,
    socket_axis,
    transfer_cube_keys,
)
from safecontract.sim_server.policies.base import PolicyInputError

__all__ = ["ACTION_SPAN", "TASK_XML", "AlohaExpert", "ArmIK", "Keyframe", "joint_names"]

TASK_XML: dict[str, str] = {
    "transfer-cube": "bimanual_viperx_transfer_cube.xml",
    "insertion": "bimanual_viperx_insertion.xml",
}
ACTION_DIM = 14

# Tool point in the gripper_link frame (m along the gripper x axis; fingertip at 0.1537).
TCP_CUBE = 0.13
TCP_INSERTION = 0.145

# The range the expert's actions span per task, for metadata action_low / action_high (faults scale
# their default magnitudes by it). Measured: per-joint min / max of the executed actions over seeds
# 0-49 (H = K = 10), rounded outward to 0.01; each joint's span is at least 0.1 (rad or g units) so
# that joints the schedule barely moves (the left waist in TransferCube) still get a usable scale.
# These are NOT limits: the hard envelope is the MJCF robot profile.
_SPAN_MEASURED: dict[str, tuple[list[float], list[float]]] = {
    "transfer-cube": (
        [-0.01, -0.97, 0.74, -0.01, -0.66, -0.01, 0.09, -0.45, -0.98, 0.24, -0.86, -0.65, -1.29, 0.0],
        [0.04, -0.09, 1.17, 0.13, -0.29, 1.58, 1.0, 0.43, 0.32, 1.17, 0.91, 0.72, 1.21, 1.0],
    ),
    "insertion": (
        [-0.45, -1.0, 0.35, -0.74, -0.31, -1.07, 0.0, -0.5, -1.0, 0.22, -0.87, -0.31, -1.3, 0.0],
        [0.49, 0.03, 1.17, 0.71, 0.91, 1.13, 1.0, 0.49, 0.05, 1.18, 0.89, 1.0, 1.27, 1.0],
    ),
}


def _widen(lo: list[float], hi: list[float], min_span: float = 0.1) -> tuple[list[float], list[float]]:
    out_lo, out_hi = [], []
    for a, b in zip(lo, hi, strict=True):
        pad = max(0.0, min_span - (b - a)) / 2.0
        out_lo.append(round(a - pad, 4))
        out_hi.append(round(b + pad, 4))
    return out_lo, out_hi


ACTION_SPAN: dict[str, tuple[list[float], list[float]]] = {k: _widen(*v) for k, v in _SPAN_MEASURED.items()}
ACTION_SPAN["auto"] = (
    [min(a, b) for a, b in zip(ACTION_SPAN["transfer-cube"][0], ACTION_SPAN["insertion"][0], strict=True)],
    [max(a, b) for a, b in zip(ACTION_SPAN["transfer-cube"][1], ACTION_SPAN["insertion"][1], strict=True)],
)

def joint_names() -> list[str]:
    """The 14 action names: left_waist ... left_gripper, right_waist ... right_gripper."""
    return [f"{s}_{j}" for s in SIDES for j in (*ARM_JOINTS, "gripper")]


def canonical_task(task: str) -> str:
    """'transfer-cube' | 'insertion' | 'auto' (accepts 'aloha-' prefixes and underscores)."""
    t = str(task).strip().lower().replace("_", "-")
    if t.startswith("aloha-"):
        t = t[len("aloha-"):]
    if t not in TASK_XML and t != "auto":
        raise ValueError(f"unknown ALOHA task {task!r}; choose 'transfer-cube', 'insertion' or 'auto'")
    return t


N_OBJECTS: dict[str, int] = {"transfer-cube": 1, "insertion": 2}  # free-joint objects in sim_state


# -------------------------------------------------------------------------------------------------
# The policy
# -------------------------------------------------------------------------------------------------
@dataclass
class _Plan:
    """Per-episode plan: keyframes per arm, the tool points, cached joint solutions per step."""

    task: str  # "transfer-cube" | "insertion"
    keys: dict[str, list[Keyframe]]
    tcp: dict[str, float]
    q_home: dict[str, np.ndarray]
    solved: dict[int, np.ndarray]  # step -> (14,) action (open-loop part and latest closed-loop)
    # Insertion only
    peg_tip_offset: np.ndarray | None = None  # in the right gripper frame (m), measured
    offset_frozen: bool = False


class AlohaExpert:
    """ChunkPolicy: scripted joint-space expert for ALOHA TransferCube and Insertion.

    Args:
        task: "transfer-cube" | "insertion" (or "aloha-..." names), or "auto": take the task of each
            episode from the length of its first ``sim_state`` (8 -> TransferCube, 15 -> Insertion),
            for a server that does not know which task its robot runs.
        action_horizon: H, steps per chunk.
    """

    def __init__(self, task: str = "auto", action_horizon: int = 10) -> None:
        import mujoco
        from gym_aloha.constants import ASSETS_DIR

        if isinstance(action_horizon, bool) or int(action_horizon) < 1:
            raise ValueError(f"action_horizon must be >= 1, got {action_horizon}")
        self.task = canonical_task(task)
        self.action_horizon = int(action_horizon)
        # Both MJCFs include the same two arm files (identical kinematics and joint ranges), so "auto"
        # can run its IK on either; the objects in the model are never used by the IK.
        self.xml_path = Path(ASSETS_DIR) / TASK_XML["transfer-cube" if self.task == "auto" else self.task]
        self.model = mujoco.MjModel.from_xml_path(str(self.xml_path))
        self.data = mujoco.MjData(self.model)
        self.arms = {side: ArmIK(self.model, self.data, side) for side in SIDES}
        # y of the arm bases (both 0.5 m in gym-aloha's MJCF): the plane the arm links move in at waist 0.
        self.base_y = float(self.model.body("vx300s_right").pos[1])
        if abs(float(self.model.body("vx300s_left").pos[1]) - self.base_y) > 1e-9:
            raise ValueError("the ALOHA expert assumes both arm bases at the same y")
        self.metadata: dict[str, Any] = {
            "policy": "aloha-expert",
            "task": self.task,
            "action_dim": ACTION_DIM,
            "action_horizon": self.action_horizon,
            "obs_keys": ["observation.state", "sim_state"],
            "kind": "scripted",
            "joint_names": joint_names(),
            "action_low": ACTION_SPAN[self.task][0],
            "action_high": ACTION_SPAN[self.task][1],
            "dt": 0.02,
            "description": "scripted ALOHA expert (keyframes + damped-least-squares IK)",
        }
        self._plan: _Plan | None = None
        self._t = 0  # fallback step counter when sim_state carries no step

    # -- protocol -------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: forget the plan (the expert is deterministic; the seed is unused)."""
        self._plan = None
        self._t = 0

    def infer(self, obs: dict) -> np.ndarray:
        """Next (H, 14) chunk of joint targets (rad) + grippers (0..1) for steps t..t+H-1."""
        if bool(obs.get("reset", False)):
            self.reset(obs.get("seed"))
        state, step, objects, task = self.parse_observation(obs)
        t = self._t if step is None else step
        if self._plan is None or t == 0 or self._plan.task != task:
            self._plan = self._make_plan(state, objects, task)
        steps = range(t, t + self.action_horizon)
        if task == "insertion" and t + self.action_horizon > 150:
            chunk = self._insertion_closed_loop(state, objects, t)
        else:
            chunk = np.stack([self._open_loop_action(k) for k in steps])
        self._t = t + self.action_horizon
        return chunk

    # -- observation ----------------------------------------------------------------------------
    def parse_observation(self, obs: dict) -> tuple[np.ndarray, int | None, np.ndarray, str]:
        """(joint state (14,), step or None, object poses (n_objects, 7), task) from a wire observation."""
        if "observation.state" not in obs:
            raise PolicyInputError("ALOHA expert needs 'observation.state' (14 joint values)")
        state = np.asarray(obs["observation.state"], dtype=np.float64).reshape(-1)
        if state.shape != (ACTION_DIM,):
            raise PolicyInputError(f"'observation.state' must have {ACTION_DIM} values, got shape {state.shape}")
        if "sim_state" not in obs:
            raise PolicyInputError("ALOHA expert needs the privileged 'sim_state' (object poses)")
        ss = np.asarray(obs["sim_state"], dtype=np.float64).reshape(-1)
        if self.task == "auto":
            task = next((k for k, m in N_OBJECTS.items() if ss.size in (7 * m, 7 * m + 1)), None)
            if task is None:
                raise PolicyInputError(
                    f"'sim_state' must have 8 (TransferCube) or 15 (Insertion) values, got {ss.size}")
        else:
            task = self.task
        n = 7 * N_OBJECTS[task]
        if ss.size == n + 1:
            if not math.isfinite(ss[0]) or ss[0] < 0 or ss[0] != round(ss[0]):
                raise PolicyInputError("'sim_state'[0] must be the episode step (a non-negative integer)")
            step: int | None = int(ss[0])
            poses = ss[1:]
        elif ss.size == n:
            step, poses = None, ss
        else:
            raise PolicyInputError(f"'sim_state' for {task} must have {n + 1} values ([step, poses]), got {ss.size}")
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(poses))):
            raise PolicyInputError("ALOHA expert got a non-finite observation")
        return state, step, poses.reshape(N_OBJECTS[task], 7), task

    # -- planning -------------------------------------------------------------------------------
    def _make_plan(self, state: np.ndarray, objects: np.ndarray, task: str) -> _Plan:
        tcp = TCP_CUBE if task == "transfer-cube" else TCP_INSERTION
        q_home = {"left": state[0:6].copy(), "right": state[7:13].copy()}
        g_home = {"left": float(state[6]), "right": float(state[13])}
        home: dict[str, Keyframe] = {}
        for side in SIDES:
            p, r = self.arms[side].fk(q_home[side], tcp)
            home[side] = Keyframe(0, p, r, g_home[side])
        if task == "transfer-cube":
            keys = transfer_cube_keys(home, objects[0], self.base_y)
        else:
            keys = insertion_keys(home, objects[0], objects[1], self.base_y)
        return _Plan(task=task, keys=keys, tcp={"left": tcp, "right": tcp}, q_home=q_home, solved={})

    # -- joint targets --------------------------------------------------------------------------
    def _warm(self, side: str, step: int) -> np.ndarray:
        """Warm start for `step`: the cached solution of step-1 (or the nearest earlier), else home."""
        plan = self._plan
        assert plan is not None
        sl = slice(0, 6) if side == "left" else slice(7, 13)
        for k in range(step - 1, max(-1, step - 400), -1):
            if k in plan.solved:
                return plan.solved[k][sl]
        return plan.q_home[side]

    def _solve_arm(self, side: str, step: int, p: np.ndarray, r: np.ndarray) -> np.ndarray:
        plan = self._plan
        assert plan is not None
        return self.arms[side].solve(self._warm(side, step), p, r, plan.tcp[side])

    def _open_loop_action(self, step: int) -> np.ndarray:
        """(14,) action of the keyframe schedule at `step` (cached; computed in step order)."""
        plan = self._plan
        assert plan is not None
        last_key = max(plan.keys["left"][-1].t, plan.keys["right"][-1].t)
        k_eff = min(step, last_key)  # beyond the schedule: hold the final target
        if k_eff in plan.solved:
            return plan.solved[k_eff].copy()
        # Fill every missing step up to k_eff in order so each solve is warm-started by its predecessor.
        first = max((k for k in plan.solved if k < k_eff), default=-1) + 1
        for k in range(first, k_eff + 1):
            action = np.empty(ACTION_DIM)
            for side, off in (("left", 0), ("right", 7)):
                p, r, g = interpolate(plan.keys[side], k)
                action[off:off + 6] = self._solve_arm(side, k, p, r)
                action[off + 6] = min(1.0, max(0.0, g))
            plan.solved[k] = action
        return plan.solved[k_eff].copy()

    def _insertion_closed_loop(self, state: np.ndarray, objects: np.ndarray, t0: int) -> np.ndarray:
        """Chunk for steps t0.. when it reaches step 150+: right hand servoes the peg tip to the socket."""
        plan = self._plan
        assert plan is not None
        arm = self.arms["right"]
        peg, socket = objects[0], objects[1]
        # In-hand tip offset (right gripper frame), measured from the observation once the peg is
        # lifted and frozen at the first call at or after step 150 (contacts later would bias it).
        if not plan.offset_frozen and t0 >= 120:
            p_tcp, r_g = arm.fk(state[7:13], plan.tcp["right"])
            plan.peg_tip_offset = r_g.T @ (peg_tip(peg) - p_tcp)
            plan.offset_frozen = t0 >= 150
        offset_hand = plan.peg_tip_offset if plan.peg_tip_offset is not None else NOMINAL_TIP_OFFSET_HAND
        offset_world = R_RIGHT_PICK @ offset_hand  # the commanded orientation is constant from the grasp on
        # Socket pose: observed once the left hand has carried it to its hold point; before that
        # (a chunk that starts before 150) the nominal hold pose.
        if t0 >= 150:
            s_centre, s_axis = socket[0:3].copy(), socket_axis(socket)
        else:
            s_centre, s_axis = SOCKET_HOLD.copy(), np.array([1.0, 0.0, 0.0])
        mouth = s_centre + SOCKET_HALF_LENGTH * s_axis
        p_pre = plan.keys["right"][-1].p
        chunk = np.empty((self.action_horizon, ACTION_DIM))
        for i, k in enumerate(range(t0, t0 + self.action_horizon)):
            action = self._open_loop_action(k)  # left arm (holds S after 150) and right before 150
            if k > 150:
                if k <= 175:
                    # Smoothstep blend from the pre-align command to "tip 3 cm outside the mouth,
                    # on the axis", with a 3 cm height offset that shrinks to 0 (no target jumps).
                    s = smoothstep((k - 150) / 25.0)
                    tip = mouth + 0.03 * s_axis + np.array([0.0, 0.0, 0.03 * (1.0 - s)])
                    p_cmd = (1.0 - s) * p_pre + s * (tip - offset_world)
                else:
                    # Slide along the axis: tip from mouth + 3 cm to 1 cm past the pin face (mouth - 3 cm).
                    u = min(1.0, (k - 175) / 40.0)
                    tip = mouth + (0.03 - 0.06 * u) * s_axis
                    p_cmd = tip - offset_world
                q = self._solve_arm("right", k, p_cmd, R_RIGHT_PICK)
                action[7:13] = q
                action[13] = 0.0
                # Cache the closed-loop solution so the next step (and next call) warm-starts from it.
                plan.solved[k] = action.copy()
            chunk[i] = action
        return chunk
