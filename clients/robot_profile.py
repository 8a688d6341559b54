"""Robot profiles: the hard joint envelope of a simulated robot, read from its model, never from gym.

A robot profile is a JSON-safe dict (DESIGN.md "Simulated tasks")::

    {"name", "joint_names": [...D], "lower": [...D], "upper": [...D], "source": "mjcf" | "env",
     "state_key": "observation.state", ...}

Calibration uses it as the hard envelope a calibrated contract may never exceed. ``state_key`` names
the observation key that holds the robot's current position **in action units** (what a hold
before the first executed action must answer with, instead of an invented pose):

* PushT: ``"observation.state"`` = gym-pusht's ``agent_pos`` (2,) [x, y] px; the action is the
  agent's absolute target [x, y] px, so the units match.
* ALOHA: ``"observation.state"`` = gym-aloha's ``agent_pos`` = ``get_qpos`` (14,): the 6 arm joint
  positions (rad) per side, the same joints and units as the action's joint targets, and each
  gripper as ``normalize_puppet_gripper_position(finger qpos)``, the inverse of the map the action's
  normalised command g goes through (``unnormalize_puppet_gripper_position``), so the units match
  too (the finger's ctrlrange keeps the observed value inside about [0.065, 0.975] of [0, 1]).

``robot_profile_for(task)`` gives any task's profile without building its env.

ALOHA (gym-aloha 0.1.5, both tasks share the two ViperX 300s arms). The 14-dim action is
``[left waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, gripper, right ...same]``:

* arm joints: absolute joint targets in rad; the limits are the MJCF's ``jnt_range`` of
  ``vx300s_{left,right}/{waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate}``
  (the position actuators' ``ctrlrange`` is identical; the profile records both and they are
  checked equal). gym's declared ``Box(-1, 1)`` action space is wrong (the start pose has elbow
  1.16 rad) and is never used.
* gripper: gym-aloha's normalised command g (0 = closed, 1 = open). ``BimanualViperXTask.before_step``
  maps it to the finger target ``f = unnormalize_puppet_gripper_position(g) = g * (0.058 - 0.01844)
  + 0.01844`` (m) and the finger actuator clamps f to its ``ctrlrange`` [0.021, 0.057] m. So
  g in [0, 1] maps onto [0.01844, 0.058] m, which covers the whole actuated finger travel; every g
  in [0, 1] is a meaningful command and anything outside only saturates. The envelope is therefore
  [0, 1]; the sub-range that actually moves the fingers (the ctrlrange mapped back through the
  inverse, ``normalize_puppet_gripper_position``: about [0.0647, 0.9747]) is recorded under
  ``"gripper"["effective_range"]`` for information.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

ALOHA_TASKS: dict[str, str] = {
    # task -> MJCF file in gym_aloha/assets
    "transfer-cube": "bimanual_viperx_transfer_cube.xml",
    "insertion": "bimanual_viperx_insertion.xml",
}
ARM_JOINTS: tuple[str, ...] = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
SIDES: tuple[str, ...] = ("left", "right")
ALOHA_JOINT_NAMES: tuple[str, ...] = tuple(
    f"{side}_{j}" for side in SIDES for j in (*ARM_JOINTS, "gripper")
)
STATE_KEY = "observation.state"  # both tasks; units checked in the module docstring
PUSHT_WORKSPACE: tuple[float, float] = (0.0, 512.0)  # px, gym-pusht's action box on each axis
GRIPPER_RANGE: tuple[float, float] = (0.0, 1.0)  # normalised command, see the module docstring
CONTROL_HZ = 50  # gym_aloha.constants.DT = 0.02 s
MAX_STEPS = 300  # gym TimeLimit of both registered envs


def canonical_aloha_task(task: str) -> str:
    """'transfer-cube' | 'insertion' (also accepts the 'aloha-' prefixed SimTask names and '_')."""
    t = str(task).strip().lower().replace("_", "-")
    if t.startswith("aloha-"):
        t = t[len("aloha-"):]
    if t not in ALOHA_TASKS:
        raise ValueError(f"unknown ALOHA task {task!r}; choose 'transfer-cube' or 'insertion'")
    return t


def aloha_xml_path(task: str) -> Path:
    """Absolute path of the task's MJCF inside the installed gym_aloha package."""
    from gym_aloha.constants import ASSETS_DIR  # light: no dm_control import

    return Path(ASSETS_DIR) / ALOHA_TASKS[canonical_aloha_task(task)]


def aloha_profile_from_model(model: Any, task: str) -> dict[str, Any]:
    """Build the ALOHA robot profile from a compiled ``mujoco.MjModel`` (or dm_control's wrapper).

    ``model`` needs ``jnt_range``, ``actuator_ctrlrange`` and name lookup (``model.joint(name)`` /
    ``model.actuator(i)``). Raises ValueError if an expected joint is missing, or if the actuator
    ctrlrange disagrees with the joint range (the profile would then be ambiguous).
    """
    import mujoco
    import numpy as np
    from gym_aloha.constants import START_ARM_POSE, normalize_puppet_gripper_position

    t = canonical_aloha_task(task)
    raw = getattr(model, "ptr", model)  # dm_control MjModel wrapper -> mujoco.MjModel
    lower: list[float] = []
    upper: list[float] = []
    mjcf_joints: list[str] = []
    finger_ctrl: dict[str, list[float]] = {}
    for side in SIDES:
        for j in ARM_JOINTS:
            name = f"vx300s_{side}/{j}"
            jid = mujoco.mj_name2id(raw, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"MJCF has no joint {name!r}")
            lo, hi = (float(v) for v in raw.jnt_range[jid])
            act = _actuator_for_joint(raw, jid)
            if act is not None and not np.allclose(raw.actuator_ctrlrange[act], (lo, hi)):
                raise ValueError(f"actuator ctrlrange of {name} differs from its jnt_range")
            lower.append(lo)
            upper.append(hi)
            mjcf_joints.append(name)
        finger = f"vx300s_{side}/left_finger"
        fid = mujoco.mj_name2id(raw, mujoco.mjtObj.mjOBJ_JOINT, finger)
        if fid < 0:
            raise ValueError(f"MJCF has no joint {finger!r}")
        act = _actuator_for_joint(raw, fid)
        if act is None:
            raise ValueError(f"MJCF has no actuator for {finger!r}")
        finger_ctrl[side] = [float(v) for v in raw.actuator_ctrlrange[act]]
        lower.append(GRIPPER_RANGE[0])
        upper.append(GRIPPER_RANGE[1])
        mjcf_joints.append(finger)
    # Both fingers share one actuator range in gym-aloha's assets; report the left hand's.
    f_lo, f_hi = finger_ctrl["left"]
    effective = [float(normalize_puppet_gripper_position(f_lo)), float(normalize_puppet_gripper_position(f_hi))]
    start = np.asarray(START_ARM_POSE, dtype=np.float64)
    start_action = [
        *start[0:6], float(normalize_puppet_gripper_position(start[6])),
        *start[8:14], float(normalize_puppet_gripper_position(start[14])),
    ]
    return {
        "name": f"aloha-{t}",
        "task": t,
        "joint_names": list(ALOHA_JOINT_NAMES),
        "lower": lower,
        "upper": upper,
        "units": ["rad"] * 6 + ["normalized"] + ["rad"] * 6 + ["normalized"],
        "source": "mjcf",
        "state_key": STATE_KEY,
        "mjcf": {"xml": ALOHA_TASKS[t], "joints": mjcf_joints},
        "gripper": {
            "range": list(GRIPPER_RANGE),
            "effective_range": effective,
            "finger_ctrlrange_m": finger_ctrl["left"],
            "mapping": "finger_m = g * (0.058 - 0.01844) + 0.01844 (gym_aloha unnormalize_puppet_gripper_position)",
            "open": 1.0,
            "closed": 0.0,
        },
        "start_pose": [float(v) for v in start_action],
        "control_hz": CONTROL_HZ,
        "max_steps": MAX_STEPS,
    }


def _actuator_for_joint(model: Any, joint_id: int) -> int | None:
    """Index of the first actuator whose transmission is ``joint_id`` (None if there is none)."""
    import mujoco

    for i in range(model.nu):
        if model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[i, 0] == joint_id:
            return i
    return None


def pusht_robot_profile() -> dict[str, Any]:
    """PushT's profile: the agent target's workspace [0, 512]^2 px (the env clips actions to it)."""
    lo, hi = PUSHT_WORKSPACE
    return {"name": "pusht", "joint_names": ["x", "y"], "lower": [lo, lo], "upper": [hi, hi],
            "source": "env", "state_key": STATE_KEY}


def robot_profile_for(task: str) -> dict[str, Any]:
    """The profile of a SimTask name ("pusht", "aloha-transfer-cube", "aloha-insertion"), no env built."""
    if task == "pusht":
        return pusht_robot_profile()
    if str(task).startswith("aloha-"):
        return aloha_robot_profile(canonical_aloha_task(task))
    raise ValueError(f"no robot profile for task {task!r}")


def aloha_robot_profile(task: str = "transfer-cube") -> dict[str, Any]:
    """The ALOHA profile of ``task``, compiled from the installed gym-aloha MJCF (no gym env built)."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(aloha_xml_path(task)))
    return aloha_profile_from_model(model, task)


def write_robot_profile(path: str | os.PathLike[str], task: str = "transfer-cube") -> dict[str, Any]:
    """Write ``aloha_robot_profile(task)`` as JSON to ``path`` (parents created); returns the profile."""
    profile = aloha_robot_profile(task)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(profile, indent=2) + "\n", encoding="utf-8")
    return profile


def load_robot_profile(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a profile written by ``write_robot_profile``; ValueError if required keys are missing."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    for key in ("name", "joint_names", "lower", "upper", "source"):
        if key not in data:
            raise ValueError(f"robot profile {path} lacks {key!r}")
    if not (len(data["joint_names"]) == len(data["lower"]) == len(data["upper"])):
        raise ValueError(f"robot profile {path}: joint_names/lower/upper lengths differ")
    return data
