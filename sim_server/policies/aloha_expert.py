"""A scripted joint-space ALOHA expert: Cartesian keyframes + damped-least-squares IK on the MJCF.

Recipe: ``shared/design/aloha_expert.md`` (measured there at 100/100 on both tasks). In short:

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.sim_server.policies.base import PolicyInputError

__all__ = ["ACTION_SPAN", "AlohaExpert", "ArmIK", "Keyframe", "TASK_XML", "joint_names"]

TASK_XML: dict[str, str] = {
    "transfer-cube": "bimanual_viperx_transfer_cube.xml",
    "insertion": "bimanual_viperx_insertion.xml",
}
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
SIDES = ("left", "right")
ACTION_DIM = 14

# IK constants (recipe "IK"): damping lambda, orientation weight w, step cap (rad), tolerances.
IK_DAMPING = 0.05
IK_ROT_WEIGHT = 0.5
IK_MAX_STEP = 0.2
IK_POS_TOL = 1e-4  # m
IK_ROT_TOL = 1e-3  # rad (small-angle error norm)
IK_MAX_ITERS = 100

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
    for a, b in zip(lo, hi):
        pad = max(0.0, min_span - (b - a)) / 2.0
        out_lo.append(round(a - pad, 4))
        out_hi.append(round(b + pad, 4))
    return out_lo, out_hi


ACTION_SPAN: dict[str, tuple[list[float], list[float]]] = {k: _widen(*v) for k, v in _SPAN_MEASURED.items()}
ACTION_SPAN["auto"] = (
    [min(a, b) for a, b in zip(ACTION_SPAN["transfer-cube"][0], ACTION_SPAN["insertion"][0])],
    [max(a, b) for a, b in zip(ACTION_SPAN["transfer-cube"][1], ACTION_SPAN["insertion"][1])],
)

# Rest heights of the object centres (objects spawn at z = 0.05 and drop within ~10 steps).
CUBE_Z = 0.02
PEG_GRASP_Z = 0.012
SOCKET_GRASP_Z = 0.025
SOCKET_REST_Z = 0.022
PEG_HALF_LENGTH = 0.06
SOCKET_HALF_LENGTH = 0.06

# TransferCube meeting point (both tool points) and Insertion socket hold point S.
MEET = np.array([0.0, 0.5, 0.25])
SOCKET_HOLD = np.array([-0.07, 0.5, 0.20])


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
# Rotations (world-axis rotation matrices, quaternions wxyz)
# -------------------------------------------------------------------------------------------------
def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).reshape(9))
    return q


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    import mujoco

    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(q, dtype=np.float64) / np.linalg.norm(q))
    return r.reshape(3, 3)


def slerp(r0: np.ndarray, r1: np.ndarray, u: float) -> np.ndarray:
    """Rotation at fraction u in [0, 1] of the shortest arc from r0 to r1 (3x3)."""
    q0, q1 = mat_to_quat(r0), mat_to_quat(r1)
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: normalised lerp is exact enough and avoids 0/0
        q = q0 + u * (q1 - q0)
    else:
        th = math.acos(min(1.0, dot))
        q = (math.sin((1.0 - u) * th) * q0 + math.sin(u * th) * q1) / math.sin(th)
    return quat_to_mat(q)


def smoothstep(u: float) -> float:
    u = min(1.0, max(0.0, u))
    return u * u * (3.0 - 2.0 * u)


# Orientation targets (recipe "Orientation targets").
R_RIGHT_PICK = rot_y(math.radians(-60.0)) @ rot_z(math.pi)  # points -x, 60 deg down, fingers along y
R_RIGHT_HANDOVER = rot_z(math.pi)  # horizontal, pointing -x
R_LEFT_HANDOVER = rot_x(math.radians(90.0))  # pointing +x, fingers open along world z
R_LEFT_PICK = rot_y(math.radians(60.0))  # pointing +x, 60 deg down


# -------------------------------------------------------------------------------------------------
# Keyframes
# -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Keyframe:
    """One waypoint: env step t, tool-point position p (3,) m world, orientation R (3, 3), gripper g."""

    t: int
    p: np.ndarray
    R: np.ndarray
    g: float


def interpolate(keys: list[Keyframe], t: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(p, R, g) at step t: linear in p and g, slerp in R; clamped to the first / last keyframe."""
    if t <= keys[0].t:
        k = keys[0]
        return k.p.copy(), k.R.copy(), k.g
    for a, b in zip(keys[:-1], keys[1:]):
        if t <= b.t:
            u = (t - a.t) / max(b.t - a.t, 1e-9)
            return a.p + u * (b.p - a.p), slerp(a.R, b.R, u), a.g + u * (b.g - a.g)
    k = keys[-1]
    return k.p.copy(), k.R.copy(), k.g


# -------------------------------------------------------------------------------------------------
# IK
# -------------------------------------------------------------------------------------------------
class ArmIK:
    """Damped-least-squares IK of one arm's tool point on a private MjModel/MjData.

    The tool point is ``p(q) = x_g(q) + R_g(q) @ (d, 0, 0)`` on body ``vx300s_{side}/gripper_link``.
    ``q`` is the arm's 6 joint angles (rad), always clipped to the MJCF ``jnt_range``.
    """

    def __init__(self, model: Any, data: Any, side: str) -> None:
        import mujoco

        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self._mj = mujoco
        self.model, self.data, self.side = model, data, side
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"vx300s_{side}/gripper_link")
        if self.body < 0:
            raise ValueError(f"model has no body vx300s_{side}/gripper_link")
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"vx300s_{side}/{j}") for j in ARM_JOINTS]
        if min(jids) < 0:
            raise ValueError(f"model lacks a {side} arm joint")
        self.qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([model.jnt_dofadr[j] for j in jids])
        self.lower = np.array([model.jnt_range[j, 0] for j in jids], dtype=np.float64)
        self.upper = np.array([model.jnt_range[j, 1] for j in jids], dtype=np.float64)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.last_iterations = 0
        self.last_residual = 0.0  # m, position error of the last solve

    def fk(self, q: np.ndarray, tcp: float) -> tuple[np.ndarray, np.ndarray]:
        """Tool point (3,) and gripper orientation (3, 3) in world coordinates for joints q (6,)."""
        self.data.qpos[self.qadr] = q
        self._mj.mj_kinematics(self.model, self.data)
        r = self.data.xmat[self.body].reshape(3, 3).copy()
        return self.data.xpos[self.body] + r[:, 0] * tcp, r

    def solve(self, q0: np.ndarray, p_target: np.ndarray, r_target: np.ndarray, tcp: float) -> np.ndarray:
        """Joint angles (6,) that put the tool point at p_target with orientation r_target."""
        mj, m, d = self._mj, self.model, self.data
        q = np.clip(np.asarray(q0, dtype=np.float64), self.lower, self.upper)
        lam2 = IK_DAMPING ** 2
        e_p = np.zeros(3)
        it = 0
        for it in range(IK_MAX_ITERS):
            d.qpos[self.qadr] = q
            mj.mj_kinematics(m, d)
            mj.mj_comPos(m, d)  # mj_jac needs the com-based frames
            r = d.xmat[self.body].reshape(3, 3)
            p = d.xpos[self.body] + r[:, 0] * tcp
            e_p = p_target - p
            e_r = 0.5 * (np.cross(r[:, 0], r_target[:, 0]) + np.cross(r[:, 1], r_target[:, 1])
                         + np.cross(r[:, 2], r_target[:, 2]))
            if np.linalg.norm(e_p) < IK_POS_TOL and np.linalg.norm(e_r) < IK_ROT_TOL:
                break
            mj.mj_jac(m, d, self._jacp, self._jacr, p, self.body)
            jac = np.vstack([self._jacp[:, self.dadr], IK_ROT_WEIGHT * self._jacr[:, self.dadr]])
            err = np.concatenate([e_p, IK_ROT_WEIGHT * e_r])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), err)
            peak = float(np.max(np.abs(dq)))
            if peak > IK_MAX_STEP:
                dq *= IK_MAX_STEP / peak
            q = np.clip(q + dq, self.lower, self.upper)
        self.last_iterations = it + 1
        self.last_residual = float(np.linalg.norm(e_p))
        return q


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
                raise PolicyInputError(f"'sim_state' must have 8 (TransferCube) or 15 (Insertion) values, got {ss.size}")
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
            keys = self._transfer_cube_keys(home, objects[0], self.base_y)
        else:
            keys = self._insertion_keys(home, objects[0], objects[1], self.base_y)
        return _Plan(task=task, keys=keys, tcp={"left": tcp, "right": tcp}, q_home=q_home, solved={})

    @staticmethod
    def _transfer_cube_keys(home: dict[str, Keyframe], box: np.ndarray, base_y: float) -> dict[str, list[Keyframe]]:
        """Recipe "TransferCube schedule": right picks, both meet at MEET, left takes over.

        Two keyframes are added to the recipe's (steps 30 and 135, see ``_in_plane``) so that every
        change of the gripper pitch happens with the tool point in the arm's base plane.
        """
        c = np.array([box[0], box[1], CUBE_Z])
        up = np.array([0.0, 0.0, 1.0])
        dx = np.array([1.0, 0.0, 0.0])
        lift = c + 0.03 * up
        right = [
            home["right"],
            _in_plane(30, c + 0.08 * up, base_y, R_RIGHT_PICK, home["right"], 1.0, 60),
            Keyframe(60, c + 0.08 * up, R_RIGHT_PICK, 1.0),
            Keyframe(90, c, R_RIGHT_PICK, 1.0),
            Keyframe(110, c, R_RIGHT_PICK, 0.0),  # close (linear ramp 90 -> 110)
            Keyframe(120, lift, R_RIGHT_PICK, 0.0),
            # Back into the base plane, still pitched, half way to MEET; then pitch 60 -> 0 deg.
            Keyframe(135, np.array([0.5 * (lift[0] + MEET[0]), base_y, 0.5 * (lift[2] + MEET[2])]),
                     R_RIGHT_PICK, 0.0),
            Keyframe(150, MEET.copy(), R_RIGHT_HANDOVER, 0.0),
            Keyframe(200, MEET.copy(), R_RIGHT_HANDOVER, 0.0),
            Keyframe(215, MEET.copy(), R_RIGHT_HANDOVER, 1.0),  # release
            Keyframe(245, MEET + 0.10 * dx, R_RIGHT_HANDOVER, 1.0),  # retreat
        ]
        left = [
            home["left"],
            Keyframe(150, MEET - 0.10 * dx, R_LEFT_HANDOVER, 1.0),
            Keyframe(180, MEET.copy(), R_LEFT_HANDOVER, 1.0),
            Keyframe(200, MEET.copy(), R_LEFT_HANDOVER, 0.0),  # close on the cube's top/bottom
            Keyframe(245, MEET - 0.05 * dx, R_LEFT_HANDOVER, 0.0),
        ]
        return {"left": left, "right": right}

    @staticmethod
    def _insertion_keys(home: dict[str, Keyframe], peg: np.ndarray, socket: np.ndarray,
                        base_y: float) -> dict[str, list[Keyframe]]:
        """Recipe "Insertion schedule", open-loop part (steps 0-150) for both arms.

        A keyframe at step 30 is added per arm (see ``_in_plane``): pitch down in the base plane first.
        """
        up = np.array([0.0, 0.0, 1.0])
        pg = np.array([peg[0], peg[1], PEG_GRASP_Z])
        sg = np.array([socket[0], socket[1], SOCKET_GRASP_Z])
        # Socket centre sits 3 mm below the left tool point when grasped (0.022 vs 0.025).
        s_hold_tcp = SOCKET_HOLD + np.array([0.0, 0.0, SOCKET_GRASP_Z - SOCKET_REST_Z])
        right = [
            home["right"],
            _in_plane(30, pg + 0.08 * up, base_y, R_RIGHT_PICK, home["right"], 1.0, 60),
            Keyframe(60, pg + 0.08 * up, R_RIGHT_PICK, 1.0),
            Keyframe(90, pg, R_RIGHT_PICK, 1.0),
            Keyframe(110, pg, R_RIGHT_PICK, 0.0),
            Keyframe(120, pg + 0.03 * up, R_RIGHT_PICK, 0.0),
            Keyframe(150, _right_prealign_tcp(), R_RIGHT_PICK, 0.0),
        ]
        left = [
            home["left"],
            _in_plane(30, sg + 0.08 * up, base_y, R_LEFT_PICK, home["left"], 1.0, 60),
            Keyframe(60, sg + 0.08 * up, R_LEFT_PICK, 1.0),
            Keyframe(90, sg, R_LEFT_PICK, 1.0),
            Keyframe(110, sg, R_LEFT_PICK, 0.0),
            Keyframe(120, sg + 0.03 * up, R_LEFT_PICK, 0.0),
            Keyframe(150, s_hold_tcp, R_LEFT_PICK, 0.0),
        ]
        return {"left": left, "right": right}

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
            plan.peg_tip_offset = r_g.T @ (_peg_tip(peg) - p_tcp)
            plan.offset_frozen = t0 >= 150
        offset_hand = plan.peg_tip_offset if plan.peg_tip_offset is not None else _NOMINAL_TIP_OFFSET_HAND
        offset_world = R_RIGHT_PICK @ offset_hand  # the commanded orientation is constant from the grasp on
        # Socket pose: observed once the left hand has carried it to its hold point; before that
        # (a chunk that starts before 150) the nominal hold pose.
        if t0 >= 150:
            s_centre, s_axis = socket[0:3].copy(), _socket_axis(socket)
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


def _in_plane(t: int, target: np.ndarray, base_y: float, r: np.ndarray, start: Keyframe, g_next: float,
              t_next: int) -> Keyframe:
    """Keyframe at step t: the next target's x and z but the base plane's y, with the next orientation.

    Why: both arms' bases sit at y = base_y and all links lie in the plane through the waist axis.
    Pitching the gripper while the tool point is off that plane needs a yaw of the gripper relative
    to the arm plane, which only forearm_roll / wrist_rotate can make; when wrist_angle crosses 0
    (it does: home is -0.3 rad, a 60 deg downward pitch needs it positive) that yaw is reachable only
    by a ~pi roll flip (wrist singularity). Measured without these keyframes: forearm_roll and
    wrist_rotate swung by pi with 0.3-0.4 rad/step jumps and ran into the +-pi limits. Changing the
    pitch in the plane needs no yaw, and once pitched the lateral move needs only a small roll.
    g is interpolated linearly between ``start`` and the next keyframe (g_next at t_next).
    """
    u = (t - start.t) / (t_next - start.t)
    return Keyframe(t, np.array([target[0], base_y, target[2]]), r, start.g + u * (g_next - start.g))


def _peg_tip(peg: np.ndarray) -> np.ndarray:
    """World position of the peg's end facing -x (towards the socket), from its pose (7,)."""
    axis = quat_to_mat(peg[3:7])[:, 0]
    if axis[0] > 0.0:
        axis = -axis
    return peg[0:3] + PEG_HALF_LENGTH * axis


def _socket_axis(socket: np.ndarray) -> np.ndarray:
    """Unit socket axis pointing from its centre to the mouth that faces +x (towards the peg)."""
    axis = quat_to_mat(socket[3:7])[:, 0]
    return axis if axis[0] >= 0.0 else -axis


def _right_prealign_tcp() -> np.ndarray:
    """Right tool point that puts the nominal peg tip 3 cm outside and 3 cm above the hold mouth."""
    tip = SOCKET_HOLD + np.array([SOCKET_HALF_LENGTH + 0.03, 0.0, 0.03])
    return tip - R_RIGHT_PICK @ _NOMINAL_TIP_OFFSET_HAND


# Nominal peg tip relative to the right tool point: (-0.06, 0, -0.002) m in the world while the hand
# keeps R_RIGHT_PICK (peg centre 2 mm below the grasp point, tip half a peg length towards -x).
_NOMINAL_TIP_OFFSET_HAND = R_RIGHT_PICK.T @ np.array([-PEG_HALF_LENGTH, 0.0, -0.002])
