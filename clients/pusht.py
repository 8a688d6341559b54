"""PushT (gym-pusht 0.1.8, ``gym_pusht/PushT-v0``) as a SimTask.

Observation on the wire (float64 unless noted), chosen from the policy's metadata ``obs_keys``:

* state mode (default; env ``obs_type="environment_state_agent_pos"``):
  ``"observation.state"`` (2,) agent [x, y] px and ``"observation.environment_state"`` (16,) the T's
  8 keypoints [x0, y0, ..., x7, y7] px (the LeRobot ``pusht_keypoints`` layout);
* pixel mode (when ``obs_keys`` contains ``"observation.image"``; env ``obs_type="pixels_agent_pos"``):
  ``"observation.image"`` (96, 96, 3) uint8 HWC and ``"observation.state"`` (2,);
* always, unless ``privileged=False``: ``"sim_state"`` (5,) [agent_x, agent_y, block_x, block_y,
  block_angle (rad, in [0, 2 pi))], privileged state for scripted experts.

Camera (``render_frame()``, asked for by the episode runner's ``camera`` option): the env's own
rendering (``env.render()``: the T, the goal and the agent's current target) at ``camera_size``
(default 160 x 160), (H, W, 3) uint8, sent as ``"observation.image"`` (``CAMERA_KEY``) in the
observations that start a chunk. ~2 ms per frame, so it is rendered only when asked.

Actions: (2,) absolute agent target in px, clipped to [0, 512] (the env's action box).
Success: coverage > 0.95 (the env terminates then). Episodes are capped at 300 steps.

Shifted worlds (``shift=``, ``clients/shifts.py``): the env is built, reset, stepped and observed
under one ``Shift`` (block_scale, damping, cog, push, obs_noise, obs_delay); ``shift_events`` lists
what happened in the episode (the push). The policy and the proxy see only the observations.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from safecontract.clients.shifts import Shift, ShiftedWorld, as_shift

MAX_STEPS = 300
SUCCESS_THRESHOLD = 0.95
CAMERA_KEY = "observation.image"


class PushTTask:
    """gym-pusht PushT-v0 with exactly one seeded reset per episode."""

    name = "pusht"
    action_dim = 2
    max_steps = MAX_STEPS
    camera_key = CAMERA_KEY

    def __init__(self, obs_keys: Sequence[str] | None = None, *, privileged: bool = True,
                 max_steps: int = MAX_STEPS, camera_size: tuple[int, int] = (160, 160),
                 shift: Shift | str | None = None) -> None:
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # pygame's import banner
        import gymnasium as gym

        keys = list(obs_keys) if obs_keys else ["observation.state", "observation.environment_state"]
        self.pixels = "observation.image" in keys
        self.privileged = bool(privileged)
        self.max_steps = int(max_steps)
        obs_type = "pixels_agent_pos" if self.pixels else "environment_state_agent_pos"
        self.shift = as_shift(shift)
        self._world = ShiftedWorld(self.shift)
        with warnings.catch_warnings():
            # pygame (imported lazily by gym.make through gym_pusht.envs) warns about pkg_resources.
            warnings.filterwarnings("ignore", message="pkg_resources is deprecated", category=UserWarning)
            import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)

            h, w = (int(v) for v in camera_size)
            self.env = gym.make("gym_pusht/PushT-v0", obs_type=obs_type, max_episode_steps=self.max_steps,
                                visualization_height=h, visualization_width=w, **self._world.env_kwargs())
        self._world.on_make(self.env.unwrapped)
        self.reset_count = 0  # env resets done through this task (tests check one per episode)
        self._steps = 0
        self._max_coverage = 0.0

    def _wire(self, obs: dict) -> dict[str, Any]:
        out: dict[str, Any] = {"observation.state": np.asarray(obs["agent_pos"], dtype=np.float64)}
        if self.pixels:
            out["observation.image"] = np.ascontiguousarray(obs["pixels"], dtype=np.uint8)
        else:
            out["observation.environment_state"] = np.asarray(obs["environment_state"], dtype=np.float64)
        if self.privileged:
            out["sim_state"] = self.sim_state()
        return out

    def sim_state(self) -> np.ndarray:
        """(5,) [agent_x, agent_y, block_x, block_y, block_angle mod 2 pi] (px, rad)."""
        env = self.env.unwrapped
        a, b = env.agent.position, env.block.position
        return np.array([a.x, a.y, b.x, b.y, env.block.angle % (2 * math.pi)], dtype=np.float64)

    def reset(self, seed: int) -> dict[str, Any]:
        """One ``env.reset(seed=seed)``: the same seed gives the same initial state."""
        obs, _ = self.env.reset(seed=int(seed))
        self._world.on_reset(int(seed))
        self.reset_count += 1
        self._steps = 0
        self._max_coverage = 0.0
        return self._world.observe(self._wire(obs))

    @property
    def shift_events(self) -> list[dict[str, Any]]:
        """What the shift did this episode, e.g. ``[{"kind": "push", "step": 42, "velocity": [vx, vy]}]``."""
        return list(self._world.events)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], bool, dict[str, Any]]:
        """Apply a (2,) target (px); info has success, coverage, max_coverage, steps."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"PushT action must have 2 values, got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError("PushT action is not finite")
        a = np.clip(a, 0.0, 512.0)
        self._world.before_step(self.env.unwrapped, self._steps)
        obs, _reward, terminated, truncated, info = self.env.step(a)
        self._world.after_step(self.env.unwrapped, self._steps)
        self._steps += 1
        coverage = float(info["coverage"])
        self._max_coverage = max(self._max_coverage, coverage)
        success = bool(coverage > SUCCESS_THRESHOLD)
        done = bool(terminated or truncated or success or self._steps >= self.max_steps)
        return self._world.observe(self._wire(obs)), done, {
            "success": success,
            "coverage": coverage,
            "max_coverage": self._max_coverage,
            "steps": self._steps,
        }

    def render_frame(self) -> np.ndarray:
        """The current scene as (H, W, 3) uint8 (``camera_size``), the env's own rendering."""
        return np.ascontiguousarray(self.env.render(), dtype=np.uint8)

    def robot_profile(self) -> dict[str, Any]:
        """Workspace [0, 512]^2 px; ``state_key`` "observation.state" (agent px, the action's units)."""
        from safecontract.clients.robot_profile import pusht_robot_profile

        return pusht_robot_profile()

    def close(self) -> None:
        self.env.close()
