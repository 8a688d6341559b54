"""A scripted PushT expert: sampling MPC over push primitives on a private, cloned pymunk simulation.

Recipe: ``docs/design/pusht_expert.md`` (measured there at 99/100). In short:

* The planner rebuilds the gym-pusht physics (walls, kinematic agent circle r = 15 under the env's
  PD law, the T block, no friction, damping 0) in a private ``pymunk.Space`` and clones the
  observed state into it (angle *before* position; velocities copied), so rollouts match the env.
* A *primitive* = approach a pre-contact point next to one of ~50 contacts on the T's outline,
  push along the inward normal for up to N steps, then back off 2 steps. Every candidate is rolled
  out; the score is ``J_final + lambda * steps`` with the pose cost
  ``J = mean_i |R(th) u_i + x - R(th_g) u_i - x_g| + k |wrap(th - th_g)|`` (k = 30 px/rad; the
  linear angle term removes the zero-slope stall of a T turned by 180 degrees). A candidate that
  reaches the env's success test (coverage > 0.95) on the way is preferred outright.
* The policy **commits to a whole primitive**: it keeps the planned action buffer and serves chunks
  of H actions from it; it plans again only when fewer than H actions are left (planning from the
  *predicted* end state, so a chunk never straddles a re-plan) or when the observed state drifts
  from the prediction (e.g. a safety proxy clipped the actions). Re-planning every chunk fails.
* A *small* drift (agent within ``repair_agent_px``, block within ``repair_block_px`` /
  ``repair_block_rad`` of the prediction, e.g. noisy execution) is first *repaired*: the rest of the
  committed primitive is re-simulated from the observed state (~1 ms, against ~200 ms for a plan) and
  kept when its predicted end pose cost is within ``repair_cost_px`` of the plan's own; otherwise, and
  for every larger drift, the expert plans again. An exact execution never drifts, so the expert's
  nominal behaviour is unchanged by this; it keeps perturbed runs (fault profiles) from re-planning on
  every chunk, which made them 5x slower and thrash.

Observation contract (what ``safecontract.clients.pusht.PushTTask`` sends, all float64):

* ``"observation.state"``: (2,) agent position [x, y] in pixels (required);
* ``"observation.environment_state"``: (16,) the T's 8 keypoints ``[x0, y0, ..., x7, y7]`` in pixels,
  gym-pusht's ``environment_state`` (the LeRobot ``pusht_keypoints`` layout); the block pose is
  recovered from it exactly by a 2-D Procrustes fit;
* ``"sim_state"``: (5,) ``[agent_x, agent_y, block_x, block_y, block_angle]`` (privileged; used only
  when the keypoints are absent);
* ``"reset"`` (bool) / ``"seed"`` (int), optional: start of an episode (see DESIGN.md).

No velocity is observed: the agent velocity is integrated from the policy's own past actions (it
starts at 0 after a reset and contacts never change the agent's path); the block is assumed at rest
after a drift, which holds at plan time because the primitive ends by backing off.

Actions: ``infer`` returns an (H, 2) float64 chunk of absolute agent targets in pixels, in [0, 512].
The policy also works when the robot executes only K < H steps of each chunk: it finds how many of
the served steps were executed by matching the observation against its per-step prediction.

The physics clone and the T's geometry live in ``pusht_physics.py``, the planner (and ``ExpertConfig``)
in ``pusht_planner.py``; this module serves chunks from the plans and repairs or replaces them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safecontract.sim_server.policies.pusht_physics import STATE_DIM, block_pose_from_keypoints, wrap_angle
from safecontract.sim_server.policies.pusht_planner import ExpertConfig, PushTPlanner

__all__ = ["ExpertConfig", "PlanStats", "PushTExpert", "PushTPlanner"]


@dataclass
class PlanStats:
    """Counters of one episode (for benchmarks and logs)."""

    plans: int = 0
    replans_on_drift: int = 0
    repairs: int = 0  # small drifts absorbed by re-simulating the committed primitive
    plan_ms: list[float] = field(default_factory=list)


class PushTExpert:
    """ChunkPolicy: the MPC expert, serving (H, 2) chunks from a committed primitive buffer."""

    def __init__(self, action_horizon: int = 8, config: ExpertConfig | None = None) -> None:
        if int(action_horizon) < 1:
            raise ValueError(f"action_horizon must be >= 1, got {action_horizon}")
        self.action_horizon = int(action_horizon)
        self.planner = PushTPlanner(config)
        self.metadata: dict[str, Any] = {
            "policy": "pusht-expert",
            "action_dim": 2,
            "action_horizon": self.action_horizon,
            "obs_keys": ["observation.state", "observation.environment_state"],
            "task": "pusht",
            "kind": "scripted",
            "action_low": [0.0, 0.0],
            "action_high": [512.0, 512.0],
            "joint_names": ["x", "y"],
        }
        self.stats = PlanStats()
        self._actions = np.zeros((0, 2))
        self._states = np.zeros((0, STATE_DIM))
        self._cursor = 0  # first buffer index not yet confirmed executed
        self._served = 0  # actions served from the cursor in the last chunk (awaiting confirmation)
        self._last_agent_vel = (0.0, 0.0)
        self._plan_end_cost = math.inf  # pose cost J at the end of the committed buffer, as planned

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: empty buffer, agent velocity 0 (the env resets it to 0). Seed unused."""
        self.stats = PlanStats()
        self._actions = np.zeros((0, 2))
        self._states = np.zeros((0, STATE_DIM))
        self._cursor = 0
        self._served = 0
        self._last_agent_vel = (0.0, 0.0)
        self._plan_end_cost = math.inf

    @staticmethod
    def parse_observation(obs: dict) -> tuple[np.ndarray, tuple[float, float, float]]:
        """(agent position (2,), block pose (x, y, angle)) from a wire observation (see module doc)."""
        if "observation.state" in obs:
            agent = np.asarray(obs["observation.state"], dtype=np.float64).reshape(-1)[:2]
        elif "sim_state" in obs:
            agent = np.asarray(obs["sim_state"], dtype=np.float64).reshape(-1)[:2]
        else:
            raise ValueError("PushT expert needs 'observation.state' (agent position, 2 floats)")
        if "observation.environment_state" in obs:
            kp = np.asarray(obs["observation.environment_state"], dtype=np.float64).reshape(-1)
            if kp.size != 16:
                raise ValueError(f"'observation.environment_state' must hold 16 keypoint coordinates, got {kp.size}")
            pose = block_pose_from_keypoints(kp)
        elif "sim_state" in obs:
            ss = np.asarray(obs["sim_state"], dtype=np.float64).reshape(-1)
            if ss.size != 5:
                raise ValueError(f"'sim_state' must be [agent_x, agent_y, block_x, block_y, angle], got {ss.size}")
            pose = (float(ss[2]), float(ss[3]), float(ss[4]))
        else:
            raise ValueError("PushT expert needs the block pose: 'observation.environment_state' or 'sim_state'")
        if not (np.all(np.isfinite(agent)) and all(math.isfinite(v) for v in pose)):
            raise ValueError("PushT expert got a non-finite observation")
        return agent, pose

    def _matches(self, pred: np.ndarray, agent: np.ndarray, pose: tuple[float, float, float]) -> float:
        """Normalised mismatch (<= 1 means within tolerance) of a predicted row vs the observation."""
        cfg = self.planner.config
        e_agent = math.hypot(pred[0] - agent[0], pred[1] - agent[1])
        e_block = math.hypot(pred[4] - pose[0], pred[5] - pose[1])
        e_ang = abs(wrap_angle(pred[6] - pose[2]))
        return max(e_agent / cfg.drift_tol_px, e_block / cfg.drift_tol_px, e_ang / cfg.drift_tol_rad)

    def _repair(self, observed: np.ndarray, pred: np.ndarray, resume: int) -> bool:
        """Keep the committed primitive after a small drift: re-simulate ``self._actions[resume:]`` from
        the ``observed`` (10,) snapshot; accept when its end is no worse than planned (module doc)."""
        cfg = self.planner.config
        small = (math.hypot(pred[0] - observed[0], pred[1] - observed[1]) <= cfg.repair_agent_px
                 and math.hypot(pred[4] - observed[4], pred[5] - observed[5]) <= cfg.repair_block_px
                 and abs(wrap_angle(pred[6] - observed[6])) <= cfg.repair_block_rad)
        rest = self._actions[resume:]
        if not small or len(rest) == 0:
            return False
        states = self.planner.simulate(observed, rest)
        end = self.planner.end_cost(states)
        if not end <= self._plan_end_cost + cfg.repair_cost_px:
            return False
        self._actions, self._states, self._cursor = rest, states, 0
        self.stats.repairs += 1
        return True

    def infer(self, obs: dict) -> np.ndarray:
        """Next (H, 2) chunk of absolute agent targets (px) for the observation."""
        if bool(obs.get("reset", False)):
            self.reset(obs.get("seed"))  # idempotent with a server that already called reset()
        agent, pose = self.parse_observation(obs)
        observed = np.array([agent[0], agent[1], 0.0, 0.0, pose[0], pose[1], pose[2], 0.0, 0.0, 0.0])
        start: np.ndarray | None = None
        if self._served > 0:
            # How many of the served steps were executed? The best-matching predicted step.
            lo, hi = self._cursor, self._cursor + self._served
            errs = [self._matches(self._states[i], agent, pose) for i in range(lo, hi)]
            i_best = int(np.argmin(errs))
            if errs[i_best] <= 1.0:
                self._cursor = lo + i_best + 1
                self._last_agent_vel = (float(self._states[lo + i_best, 2]), float(self._states[lo + i_best, 3]))
            else:
                # Drift (e.g. the actions were modified on the way): drop the plan, keep the best
                # guess of the agent velocity, assume the block at rest, and plan from what is seen.
                vx, vy = float(self._states[lo + i_best, 2]), float(self._states[lo + i_best, 3])
                observed[2:4] = (vx, vy)
                if not self._repair(observed, self._states[lo + i_best], lo + i_best + 1):
                    self._actions = np.zeros((0, 2))
                    self._states = np.zeros((0, STATE_DIM))
                    self._cursor = 0
                    self.stats.replans_on_drift += 1
                    start = observed
        else:
            observed[2:4] = self._last_agent_vel
            if len(self._actions) - self._cursor <= 0:
                start = observed
        self._served = 0
        # Drop the executed prefix.
        self._actions = self._actions[self._cursor:]
        self._states = self._states[self._cursor:]
        self._cursor = 0
        h = self.action_horizon
        guard = 0
        while len(self._actions) < h:
            snap = self._states[-1] if len(self._states) else (start if start is not None else observed)
            acts, states = self.planner.plan(snap)
            self.stats.plans += 1
            self.stats.plan_ms.append(self.planner.last_plan_ms)
            self._actions = np.concatenate([self._actions, acts])
            self._states = np.concatenate([self._states, states])
            self._plan_end_cost = self.planner.end_cost(states)
            guard += 1
            if guard > 4 * h:  # a plan always has >= 1 action; this bounds the loop regardless
                break
        self._served = h
        return self._actions[:h].copy()
