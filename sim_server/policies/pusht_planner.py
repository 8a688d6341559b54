"""The scripted PushT expert's planner: push primitives rolled out on a cloned pymunk simulation.

``PushTPlanner.plan(snapshot)`` evaluates every push primitive (approach a pre-contact point, push
along the inward normal, back off) in a private copy of the env's physics (``pusht_physics.py``) and
returns the best action sequence with its per-step predicted states; ``simulate`` re-predicts a given
action sequence (the expert's drift repair) and ``end_cost`` scores where it ends. ``ExpertConfig``
holds the settings. The recipe and how the expert serves chunks from a plan: ``pusht_expert.py``.
Units: pixels, radians, control steps.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from safecontract.sim_server.policies.pusht_physics import (
    COG_LOCAL,
    GOAL_POSE,
    STATE_DIM,
    SUCCESS_THRESHOLD,
    WORKSPACE,
    PushTSimulator,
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


__all__ = ["ExpertConfig", "PushTPlanner"]
