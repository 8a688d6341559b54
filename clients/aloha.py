"""gym-aloha (0.1.5) TransferCube / Insertion as a SimTask, fast by default (no rendering).

Wire observation (what the policy server receives):

* ``"observation.state"``: (14,) float64, gym's ``agent_pos`` = the task's ``get_qpos``:
  ``[left 6 arm joints (rad), left gripper (normalised, 0 closed .. 1 open), right 6, right gripper]``;
* ``"observation.images.top"``: (H, W, 3) uint8 HWC from the ``top`` camera, only when rendering is on
  (``render=True``, or ``obs_keys`` asks for it);
* ``"sim_state"`` (privileged, for scripted experts; off with ``privileged=False``): float64,
  ``[step, object poses...]`` where ``step`` is the number of env steps taken in this episode
  (0 after reset; an exact integer in a float) and each pose is the object's free-joint qpos
  ``[x, y, z (m, world), qw, qx, qy, qz]`` read from ``physics.data.qpos[16:]``:
  TransferCube (8,) ``[step, box(7)]``; Insertion (15,) ``[step, peg(7), socket(7)]``.
  The step lets an expert stay on its schedule when the robot executes only part of each chunk.

Actions: (14,) ``[left 6 joint targets (rad), left gripper g, right 6, right gripper g]`` sent to the
env as they are. Never clipped to gym's declared ``Box(-1, 1)`` action space, which is wrong (the
start pose has elbow 1.16 rad); the true envelope is ``robot_profile()`` (read from the MJCF).

Rendering. The task's ``get_observation`` renders three 640x480 cameras every step (~4 steps/s on a
CPU). This class replaces it, on this env's task *instance* only, by an equivalent function that
renders nothing (``render=False``: gym's ``pixels`` entry gets a 1x1 placeholder that is never
sent) or only the ``top`` camera (``render=True``, the only camera gym reads). qpos/qvel/env_state
are computed by the task's own methods and the physics is untouched, so the dynamics are the same.
``close()`` (or ``restore_observation()``) undoes the patch. With rendering on, the shadow map is
switched off (``light_castshadow[:] = 0``, a render-only setting, ~3x faster frames).

Camera (``render_frame()``, asked for by the episode runner's ``camera`` option): the ``top`` camera at
``camera_size`` (default 240 x 320), rendered only when asked (the observations that start a chunk),
sent as ``"observation.images.top"`` (``CAMERA_KEY``); a policy that renders every step already has it.

Success: ``is_success`` (reward 4; the env terminates then). Episodes end at 300 steps (TimeLimit).
``BOX_POSE`` in gym-aloha is a module global read inside reset: resets of several envs in one process
must not run concurrently from different threads (each reset sets and reads it immediately).
"""

from __future__ import annotations

import collections
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from safecontract.clients.robot_profile import aloha_profile_from_model, canonical_aloha_task

GYM_IDS: dict[str, str] = {
    "transfer-cube": "gym_aloha/AlohaTransferCube-v0",
    "insertion": "gym_aloha/AlohaInsertion-v0",
}
OBJECTS: dict[str, tuple[str, ...]] = {"transfer-cube": ("box",), "insertion": ("peg", "socket")}
IMAGE_KEY = "observation.images.top"
CAMERA_KEY = IMAGE_KEY
STATE_KEY = "observation.state"
SIM_STATE_KEY = "sim_state"
ACTION_DIM = 14
OBJECT_QPOS_START = 16  # qpos[0:16] are the two arms (6 joints + 2 fingers each)
_PLACEHOLDER_IMAGE = np.zeros((1, 1, 3), dtype=np.uint8)  # gym's _format_raw_obs copies images["top"]


def sim_state_layout(task: str) -> list[str]:
    """Names of the ``sim_state`` entries for ``task`` (length 8 or 15)."""
    t = canonical_aloha_task(task)
    names = ["step"]
    for obj in OBJECTS[t]:
        names += [f"{obj}_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    return names


class AlohaTask:
    """SimTask over ``gymnasium.make("gym_aloha/Aloha{TransferCube,Insertion}-v0")``.

    Args:
        task: "transfer-cube" | "insertion" (the SimTask names "aloha-transfer-cube" /
            "aloha-insertion" are accepted too).
        render: render the top camera into ``"observation.images.top"``.
        obs_keys: a policy's metadata ``obs_keys``; rendering is switched on when it contains
            ``"observation.images.top"`` (in addition to ``render``).
        image_size: (height, width) of the rendered image, pixels.
        privileged: include ``"sim_state"``.
        max_steps: episode length cap (gym TimeLimit), control steps at 50 Hz.
    """

    action_dim = ACTION_DIM
    camera_key = CAMERA_KEY

    def __init__(self, task: str = "transfer-cube", render: bool = False, *,
                 obs_keys: Sequence[str] | None = None, image_size: tuple[int, int] = (480, 640),
                 privileged: bool = True, max_steps: int = 300,
                 camera_size: tuple[int, int] = (240, 320)) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must be set before dm_control loads
        import gym_aloha  # noqa: F401  (registers the envs)
        import gymnasium as gym

        self.task = canonical_aloha_task(task)
        self.name = f"aloha-{self.task}"
        self.render = bool(render) or (obs_keys is not None and IMAGE_KEY in obs_keys)
        self.privileged = bool(privileged)
        self.max_steps = int(max_steps)
        if self.max_steps < 1:
            raise ValueError("max_steps must be >= 1")
        h, w = (int(v) for v in image_size)
        if h < 1 or w < 1:
            raise ValueError(f"image_size must be positive (height, width), got {image_size}")
        self.image_size = (h, w)
        self.camera_size = (int(camera_size[0]), int(camera_size[1]))
        # disable_env_checker: the passive checker would flag the 1x1 placeholder image (it is only
        # a development aid and never changes data).
        self.env = gym.make(GYM_IDS[self.task], obs_type="pixels_agent_pos", max_episode_steps=self.max_steps,
                            observation_height=h, observation_width=w, disable_env_checker=True)
        self._dm_env = self.env.unwrapped._env  # dm_control control.Environment
        self.physics = self._dm_env.physics
        self._task_obj = self._dm_env.task
        self._patch_observation()
        if self.render:
            # Render-only model field: the 4096 shadow map dominates the frame time.
            self.physics.model.light_castshadow[:] = 0
        self.reset_count = 0  # env resets done through this task (one per episode)
        self._steps = 0
        self._max_reward = 0.0

    # -- rendering patch ------------------------------------------------------------------------
    def _patch_observation(self) -> None:
        """Shadow the class's get_observation with an instance attribute (reversible, see module doc)."""
        task_obj = self._task_obj
        render = self.render
        h, w = self.image_size

        def get_observation(physics: Any) -> collections.OrderedDict:
            # Same entries as BimanualViperXTask.get_observation, minus the two unused cameras.
            obs: collections.OrderedDict = collections.OrderedDict()
            obs["qpos"] = task_obj.get_qpos(physics)
            obs["qvel"] = task_obj.get_qvel(physics)
            obs["env_state"] = task_obj.get_env_state(physics)
            top = physics.render(height=h, width=w, camera_id="top") if render else _PLACEHOLDER_IMAGE
            obs["images"] = {"top": top}
            return obs

        task_obj.get_observation = get_observation

    def restore_observation(self) -> None:
        """Undo the rendering patch (the task class's own get_observation applies again)."""
        self._task_obj.__dict__.pop("get_observation", None)

    # -- SimTask --------------------------------------------------------------------------------
    def sim_state(self) -> np.ndarray:
        """Privileged state, float64 ``[step, object qpos (7 per object)]`` (see module doc)."""
        n = 7 * len(OBJECTS[self.task])
        poses = np.asarray(self.physics.data.qpos[OBJECT_QPOS_START:OBJECT_QPOS_START + n], dtype=np.float64)
        return np.concatenate([[float(self._steps)], poses])

    def _wire(self, obs: dict) -> dict[str, Any]:
        out: dict[str, Any] = {STATE_KEY: np.array(obs["agent_pos"], dtype=np.float64)}
        if self.render:
            out[IMAGE_KEY] = np.ascontiguousarray(obs["pixels"]["top"], dtype=np.uint8)
        if self.privileged:
            out[SIM_STATE_KEY] = self.sim_state()
        return out

    def reset(self, seed: int) -> dict[str, Any]:
        """Exactly one ``env.reset(seed=seed)``; the same seed gives the same initial state."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an int, got {type(seed).__name__}")
        obs, _ = self.env.reset(seed=int(seed))
        self.reset_count += 1
        self._steps = 0
        self._max_reward = 0.0
        return self._wire(obs)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], bool, dict[str, Any]]:
        """Apply a (14,) action (rad / normalised gripper), unclipped.

        Returns (observation, done, info) with info ``{"success", "reward", "max_reward", "steps",
        "terminated", "truncated"}``; ``done`` = success or the step cap.
        """
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"ALOHA action must have {ACTION_DIM} values, got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError("ALOHA action is not finite")
        obs, reward, terminated, truncated, info = self.env.step(a)
        self._steps += 1
        reward = float(reward)
        self._max_reward = max(self._max_reward, reward)
        success = bool(info.get("is_success", False))
        done = bool(terminated or truncated or success or self._steps >= self.max_steps)
        return self._wire(obs), done, {
            "success": success,
            "reward": reward,
            "max_reward": self._max_reward,
            "steps": self._steps,
            "terminated": bool(terminated),
            "truncated": bool(truncated),
        }

    def render_frame(self) -> np.ndarray:
        """The ``top`` camera now, (H, W, 3) uint8 at ``camera_size`` (no shadow map: a render-only setting)."""
        self.physics.model.light_castshadow[:] = 0
        h, w = self.camera_size
        return np.ascontiguousarray(self.physics.render(height=h, width=w, camera_id="top"), dtype=np.uint8)

    def robot_profile(self) -> dict[str, Any]:
        """Joint limits from this env's compiled MJCF (``physics.model``); see clients/robot_profile.py."""
        return aloha_profile_from_model(self.physics.model, self.task)

    def close(self) -> None:
        self.restore_observation()
        self.env.close()
