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

The physics clone and the T's geometry live in ``pusht_physics.py``; this module plans and serves.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any

import numpy as np

from safecontract.sim_server.policies.pusht_physics import (
    COG_LOCAL,
    GOAL_POSE,
    STATE_DIM,
    SUCCESS_THRESHOLD,
    WORKSPACE,
    PushTSimulator,
    block_pose_from_keypoints,
    cost_points,
    make_contacts,
    t_polygon_world,
    t_segment_distance,
    wrap_angle,
)


@dataclass(frozen=True)
class ExpertConfig:
    """Planner settings (pixels, control steps, radians). Defaults: the recipe's best setting."""

    push_speeds: tuple[tuple[float, int], ...] = ((4.0, 18), (10.0, 15))  # (px/step, max steps)
    release_branches: int = 3  # push lengths (lowest J) that get a release branch
    release_steps: int = 2
    release_distance: float = 25.0  # back-off target offset along the contact normal (px)
    angle_weight: float = 30.0  # k in J (px/rad)
    contact_spacing: float = 10.0
    standoff: float = 18.0  # pre-contact point = contact + standoff * normal
    contact_clearance: float = 17.5
    path_clearance: float = 19.0  # a straight approach must stay this clear of the T
    orbit_radius: float = 100.0  # detour circle around the centre of gravity
    arc_step_deg: float = 20.0
    carrot_speed: float = 20.0  # approach target speed (px/step)
    carrot_speed_final: float = 10.0  # on the final straight leg into the pre-contact point
    hold_steps: int = 2
    lambda_max: float = 0.5  # step penalty lambda = lambda_max * min(1, J_now / lambda_scale)
    lambda_scale: float = 20.0
    coverage_check_below: float = 10.0  # compute the exact coverage only when J is this small
    drift_tol_px: float = 1.0  # observed vs predicted agent/block position
    drift_tol_rad: float = 0.02
    repair_agent_px: float = 30.0  # drift small enough to repair the committed primitive (see module doc)
    repair_block_px: float = 8.0
    repair_block_rad: float = 0.1
    repair_cost_px: float = 3.0  # a repaired primitive may end at most this much worse (pose cost J, px)

    @classmethod
    def cheap(cls) -> ExpertConfig:
        """The recipe's cheaper setting (49/50 there at ~133 ms per plan)."""
        return cls(push_speeds=((8.0, 20),), release_branches=2)


class PushTPlanner:
    """Chooses and rolls out the best push primitive from a state snapshot."""

    def __init__(self, config: ExpertConfig | None = None) -> None:
        self.config = config or ExpertConfig()
        self.sim = PushTSimulator()
        self.contacts = make_contacts(self.config.contact_spacing, self.config.standoff,
                                      self.config.contact_clearance)
        self._u = cost_points()
        gx, gy, gth = GOAL_POSE
        c, s = math.cos(gth), math.sin(gth)
        self._goal_pts = self._u @ np.array([[c, s], [-s, c]]) + np.array([gx, gy])
        self._cost_cols = tuple(np.ascontiguousarray(a) for a in (self._u[:, 0], self._u[:, 1],
                                                                   self._goal_pts[:, 0], self._goal_pts[:, 1]))
        self._goal_geom = t_polygon_world(gx, gy, gth)
        self._goal_area = float(self._goal_geom.area)
        self.last_plan_ms: float = 0.0

    # -- cost ----------------------------------------------------------------------------------
    def cost(self, x: float, y: float, ang: float) -> float:
        """Pose cost J (px): mean point distance to the goal pose + angle_weight * |angle error|."""
        c, s = math.cos(ang), math.sin(ang)
        u0, u1, g0, g1 = self._cost_cols  # contiguous columns: the same floats as u[:, 0] etc.
        dx = c * u0 - s * u1 + x - g0
        dy = s * u0 + c * u1 + y - g1
        angle_error = abs(wrap_angle(ang - GOAL_POSE[2]))
        # sum / n is exactly np.mean (the same pairwise add.reduce, then one division), with less overhead.
        return float(np.sqrt(dx * dx + dy * dy).sum() / dx.size) + self.config.angle_weight * angle_error

    def coverage(self, x: float, y: float, ang: float) -> float:
        """The env's coverage: area(goal T & block T) / area(goal T)."""
        return float(self._goal_geom.intersection(t_polygon_world(x, y, ang)).area) / self._goal_area

    # -- primitives ----------------------------------------------------------------------------
    def _approach(self, state: np.ndarray, contact: np.ndarray) -> list[tuple[float, float]]:
        """Target sequence from the agent's position to the contact's pre-contact point (+ hold)."""
        cfg = self.config
        px, py = float(state[0]), float(state[1])
        bx, by, th = float(state[4]), float(state[5]), float(state[6])
        c, s = math.cos(th), math.sin(th)
        qlx, qly = contact[0] + cfg.standoff * contact[2], contact[1] + cfg.standoff * contact[3]
        qx, qy = bx + c * qlx - s * qly, by + s * qlx + c * qly
        # Agent in the block frame for the clearance test.
        rx, ry = px - bx, py - by
        plx, ply = c * rx + s * ry, -s * rx + c * ry
        legs: list[tuple[float, float, float, float, float]] = []  # (x0, y0, x1, y1, speed)
        if t_segment_distance(plx, ply, qlx, qly) >= cfg.path_clearance:
            legs.append((px, py, qx, qy, cfg.carrot_speed_final))
        else:
            gx, gy = bx + c * COG_LOCAL[0] - s * COG_LOCAL[1], by + s * COG_LOCAL[0] + c * COG_LOCAL[1]
            radius = cfg.orbit_radius
            d0 = math.hypot(px - gx, py - gy)
            phi0 = math.atan2(py - gy, px - gx) if d0 > 1e-9 else 0.0
            # Where the line through q along the world normal leaves the circle.
            nx, ny = c * contact[2] - s * contact[3], s * contact[2] + c * contact[3]
            dx, dy = qx - gx, qy - gy
            b = dx * nx + dy * ny
            disc = b * b - (dx * dx + dy * dy - radius * radius)
            t = -b + math.sqrt(max(disc, 0.0))
            ex, ey = qx + t * nx, qy + t * ny
            phi1 = math.atan2(ey - gy, ex - gx)
            dphi = wrap_angle(phi1 - phi0)
            pts = [(px, py), (gx + radius * math.cos(phi0), gy + radius * math.sin(phi0))]
            n_arc = max(1, int(math.ceil(abs(dphi) / math.radians(cfg.arc_step_deg))))
            for k in range(1, n_arc + 1):
                phi = phi0 + dphi * k / n_arc
                pts.append((gx + radius * math.cos(phi), gy + radius * math.sin(phi)))
            for (x0, y0), (x1, y1) in pairwise(pts):
                legs.append((x0, y0, x1, y1, cfg.carrot_speed))
            legs.append((pts[-1][0], pts[-1][1], qx, qy, cfg.carrot_speed_final))
        targets: list[tuple[float, float]] = []
        lo, hi = WORKSPACE
        for x0, y0, x1, y1, speed in legs:
            n = int(math.ceil(math.hypot(x1 - x0, y1 - y0) / speed))
            for k in range(1, n + 1):
                f = k / n
                targets.append((min(hi, max(lo, x0 + f * (x1 - x0))), min(hi, max(lo, y0 + f * (y1 - y0)))))
        q = (min(hi, max(lo, qx)), min(hi, max(lo, qy)))
        targets.extend([q] * cfg.hold_steps)
        return targets

    def _evaluate(self, start: np.ndarray, j_now: float) -> tuple[float, list[tuple[float, float]]]:
        """Best (score, action list) over all primitives from a snapshot."""
        cfg = self.config
        sim = self.sim
        lam = cfg.lambda_max * min(1.0, j_now / cfg.lambda_scale)
        lo, hi = WORKSPACE
        best_score = math.inf
        best_actions: list[tuple[float, float]] = []
        for contact in self.contacts:
            approach = self._approach(start, contact)
            sim.set_state(start)
            for tx, ty in approach:
                sim.step(tx, ty)
            after_approach = sim.get_state()
            n_app = len(approach)
            for speed, max_steps in cfg.push_speeds:
                sim.set_state(after_approach)
                ax, ay = approach[-1]
                push: list[tuple[float, float]] = []
                snaps: list[np.ndarray] = []
                costs: list[float] = []
                done_at = -1
                for k in range(max_steps):
                    th = sim.block.angle
                    c, s = math.cos(th), math.sin(th)
                    nx, ny = c * contact[2] - s * contact[3], s * contact[2] + c * contact[3]
                    ax, ay = min(hi, max(lo, ax - speed * nx)), min(hi, max(lo, ay - speed * ny))
                    sim.step(ax, ay)
                    push.append((ax, ay))
                    bx, by, bth = sim.block_pose()
                    j = self.cost(bx, by, bth)
                    if j < cfg.coverage_check_below and self.coverage(bx, by, bth) > SUCCESS_THRESHOLD:
                        done_at = k  # the env terminates here: nothing after it matters
                        break
                    costs.append(j)
                    snaps.append(sim.get_state())
                if done_at >= 0:
                    score = -1e6 + n_app + done_at + 1  # success: prefer the fastest
                    if score < best_score:
                        best_score, best_actions = score, approach + push
                    continue
                order = np.argsort(np.asarray(costs))[: cfg.release_branches]
                for k in order:
                    sim.set_state(snaps[k])
                    rel: list[tuple[float, float]] = []
                    for _ in range(cfg.release_steps):
                        th = sim.block.angle
                        c, s = math.cos(th), math.sin(th)
                        nx, ny = c * contact[2] - s * contact[3], s * contact[2] + c * contact[3]
                        px, py = sim.agent.position
                        tx = min(hi, max(lo, px + cfg.release_distance * nx))
                        ty = min(hi, max(lo, py + cfg.release_distance * ny))
                        sim.step(tx, ty)
                        rel.append((tx, ty))
                    bx, by, bth = sim.block_pose()
                    steps = n_app + int(k) + 1 + cfg.release_steps
                    score = self.cost(bx, by, bth) + lam * steps
                    if score < best_score:
                        best_score, best_actions = score, approach + push[: int(k) + 1] + rel
        return best_score, best_actions

    def plan(self, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plan one primitive from a (10,) snapshot.

        Returns (actions (N, 2) px, predicted states (N, 10) after each action).
        """
        t0 = time.perf_counter()
        start = np.asarray(start, dtype=np.float64)
        j_now = self.cost(float(start[4]), float(start[5]), float(start[6]))
        _, actions = self._evaluate(start, j_now)
        if not actions:  # cannot happen with a non-empty contact set; hold still rather than fail
            actions = [(float(start[0]), float(start[1]))]
        # Roll the chosen sequence out once more from the start to get the per-step prediction.
        plan = np.asarray(actions, dtype=np.float64)
        states = self.simulate(start, plan)
        self.last_plan_ms = (time.perf_counter() - t0) * 1e3
        return plan, states

    def simulate(self, start: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Predicted (N, 10) states after each of the (N, 2) target actions (px), from a (10,) snapshot."""
        self.sim.set_state(np.asarray(start, dtype=np.float64))
        states = np.empty((len(actions), STATE_DIM), dtype=np.float64)
        for i, (tx, ty) in enumerate(actions):
            self.sim.step(float(tx), float(ty))
            states[i] = self.sim.get_state()
        return states

    def end_cost(self, states: np.ndarray) -> float:
        """Pose cost J (px) of the last predicted state; -inf when the env's success test holds there."""
        x, y, ang = float(states[-1, 4]), float(states[-1, 5]), float(states[-1, 6])
        j = self.cost(x, y, ang)
        if j < self.config.coverage_check_below and self.coverage(x, y, ang) > SUCCESS_THRESHOLD:
            return -math.inf
        return j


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
