"""Kinematics of the scripted ALOHA expert: rotations, keyframes, and damped-least-squares IK.

``ArmIK`` solves one ViperX arm's 6 joint angles (rad, clipped to the MJCF ``jnt_range``) for a tool
point position (m, world) and gripper orientation (3x3, world) on a private ``MjModel``/``MjData``;
``Keyframe`` / ``interpolate`` give the (p, R, g) target at a step (linear in p and g, slerp in R).
Recipe: ``docs/design/aloha_expert.md`` ("IK"). Used by ``aloha_schedules.py`` and ``aloha_expert.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

import numpy as np

ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
SIDES = ("left", "right")

# IK constants (recipe "IK"): damping lambda, orientation weight w, step cap (rad), tolerances.
IK_DAMPING = 0.05
IK_ROT_WEIGHT = 0.5
IK_MAX_STEP = 0.2
IK_POS_TOL = 1e-4  # m
IK_ROT_TOL = 1e-3  # rad (small-angle error norm)
IK_MAX_ITERS = 100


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
    for a, b in pairwise(keys):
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
        for it in range(IK_MAX_ITERS):  # noqa: B007 (it is read after the loop: the iteration count)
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
