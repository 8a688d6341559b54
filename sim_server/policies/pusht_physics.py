"""gym-pusht's physics and the T's geometry, for the scripted expert (``pusht_expert.py``).

* constants of gym-pusht 0.1.8 (``envs/pusht.py``, checked against the source): PD gains, substeps,
  agent radius, goal pose, the T's two rectangles (block frame, pixels);
* distances from block-frame points and segments to the T (path clearance), the candidate contacts on
  its outline, the block pose recovered from gym-pusht's 8 keypoints (2-D Procrustes fit);
* ``PushTSimulator``: a private ``pymunk.Space`` that reproduces the env's dynamics step for step, so
  the planner's rollouts match what the env will do (recipe: ``docs/design/pusht_expert.md``).

Units: pixels, radians, control steps of 0.1 s (10 substeps of 0.01 s).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

# ---------------------------------------------------------------------------------------------
# gym-pusht 0.1.8 constants (envs/pusht.py), checked against the source.
# ---------------------------------------------------------------------------------------------
K_P, K_V = 100.0, 20.0  # PD gains of the agent
DT = 0.01  # physics substep (s)
N_SUBSTEPS = 10  # substeps per control step (10 Hz control)
AGENT_RADIUS = 15.0
GOAL_POSE = (256.0, 256.0, math.pi / 4)
SUCCESS_THRESHOLD = 0.95
WORKSPACE = (0.0, 512.0)
# The T in the block frame: bar x in [-60, 60], y in [0, 30]; stem x in [-15, 15], y in [30, 120].
BAR_VERTS = ((-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0))
STEM_VERTS = ((-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0))
RECTS = ((-60.0, 60.0, 0.0, 30.0), (-15.0, 15.0, 30.0, 120.0))  # (xmin, xmax, ymin, ymax)
COG_LOCAL = (0.0, 45.0)  # centre of gravity in the block frame (mean of the two shapes' centroids)

# Snapshot layout: one row of the predicted-state arrays.
# [agent_x, agent_y, agent_vx, agent_vy, block_x, block_y, block_angle, block_vx, block_vy, block_w]
STATE_DIM = 10


def wrap_angle(a: float) -> float:
    """Wrap an angle (rad) to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def cost_points() -> np.ndarray:
    """(48, 2) points filling the T in the block frame: a 9x3 grid on the bar, 3x7 on the stem."""
    bar = [(-60.0 + 120.0 / 9 * (i + 0.5), 30.0 / 3 * (j + 0.5)) for i in range(9) for j in range(3)]
    stem = [(-15.0 + 10.0 * (i + 0.5), 30.0 + 90.0 / 7 * (j + 0.5)) for i in range(3) for j in range(7)]
    return np.array(bar + stem, dtype=np.float64)


def _rect_point_dist(px: float, py: float, r: tuple[float, float, float, float]) -> float:
    dx = max(r[0] - px, 0.0, px - r[1])
    dy = max(r[2] - py, 0.0, py - r[3])
    return math.hypot(dx, dy)


def t_point_distance(px: float, py: float) -> float:
    """Distance (px) from a block-frame point to the T (0 inside)."""
    return min(_rect_point_dist(px, py, r) for r in RECTS)


def _seg_point_dist(ax: float, ay: float, bx: float, by: float, px: float, py: float) -> float:
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    t = 0.0 if den == 0.0 else min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / den))
    return math.hypot(ax + t * dx - px, ay + t * dy - py)


def _seg_rect_dist(ax: float, ay: float, bx: float, by: float, r: tuple[float, float, float, float]) -> float:
    """Distance from segment a-b to an axis-aligned rectangle (0 when they intersect)."""
    # Liang-Barsky clip: does the segment enter the rectangle?
    t0, t1 = 0.0, 1.0
    dx, dy = bx - ax, by - ay
    inside = True
    for p, q in ((-dx, ax - r[0]), (dx, r[1] - ax), (-dy, ay - r[2]), (dy, r[3] - ay)):
        if p == 0.0:
            if q < 0.0:
                inside = False
                break
        else:
            t = q / p
            if p < 0.0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
            if t0 > t1:
                inside = False
                break
    if inside:
        return 0.0
    corners = ((r[0], r[2]), (r[1], r[2]), (r[1], r[3]), (r[0], r[3]))
    d = min(_rect_point_dist(ax, ay, r), _rect_point_dist(bx, by, r))
    for cx, cy in corners:
        d = min(d, _seg_point_dist(ax, ay, bx, by, cx, cy))
    return d


def t_segment_distance(ax: float, ay: float, bx: float, by: float) -> float:
    """Distance (px) from a block-frame segment to the T."""
    return min(_seg_rect_dist(ax, ay, bx, by, r) for r in RECTS)


def make_contacts(spacing: float = 10.0, standoff: float = 18.0, clearance: float = 17.5) -> np.ndarray:
    """Candidate contacts on the T's outline, block frame: (M, 4) rows [c_x, c_y, n_x, n_y].

    Points every ~``spacing`` px along each outer face with the outward normal, plus the 6 convex
    corners with diagonal normals; a contact is kept only if its pre-contact point
    ``c + standoff * n`` is at least ``clearance`` px clear of the T (the agent radius is 15).
    """
    # Outer boundary, counter-clockwise (y up): bar bottom, right end, top right, stem right,
    # stem end, stem left, top left, left end. Outward normal of a CCW edge (dx, dy) is (dy, -dx).
    outline = [(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)]
    rows: list[tuple[float, float, float, float]] = []
    for i, (x0, y0) in enumerate(outline):
        x1, y1 = outline[(i + 1) % len(outline)]
        length = math.hypot(x1 - x0, y1 - y0)
        nx, ny = (y1 - y0) / length, -(x1 - x0) / length
        k = max(1, int(round(length / spacing)))
        for j in range(k):
            t = (j + 0.5) / k
            rows.append((x0 + t * (x1 - x0), y0 + t * (y1 - y0), nx, ny))
    s = 1.0 / math.sqrt(2.0)
    for cx, cy, nx, ny in ((-60, 0, -s, -s), (60, 0, s, -s), (60, 30, s, s), (15, 120, s, s),
                           (-15, 120, -s, s), (-60, 30, -s, s)):
        rows.append((cx, cy, nx, ny))
    kept = [r for r in rows if t_point_distance(r[0] + standoff * r[2], r[1] + standoff * r[3]) >= clearance]
    return np.array(kept, dtype=np.float64)


def _t_local_vertices() -> tuple[np.ndarray, np.ndarray]:
    """(8, 2) keypoints of the T in the block frame, in gym-pusht's ``get_keypoints`` order.

    pymunk may reorder polygon vertices (convex hull), so read them back from real shapes.
    """
    import pymunk

    body = pymunk.Body(1.0, 1.0)
    verts: list[tuple[float, float]] = []
    for vs in (BAR_VERTS, STEM_VERTS):
        shape = pymunk.Poly(body, vs)
        verts.extend((float(v.x), float(v.y)) for v in shape.get_vertices())
    local = np.array(verts, dtype=np.float64)
    return local, local - local.mean(axis=0)


_KEYPOINTS_LOCAL: tuple[np.ndarray, np.ndarray] | None = None


def block_pose_from_keypoints(keypoints: np.ndarray) -> tuple[float, float, float]:
    """Block pose (x, y, angle rad) from gym-pusht's (16,) keypoint vector, by a 2-D Procrustes fit.

    Exact (to rounding) for keypoints produced by the env: world = R(angle) @ local + position.
    """
    global _KEYPOINTS_LOCAL
    if _KEYPOINTS_LOCAL is None:
        _KEYPOINTS_LOCAL = _t_local_vertices()
    local, local_c = _KEYPOINTS_LOCAL
    w = np.asarray(keypoints, dtype=np.float64).reshape(8, 2)
    wc = w - w.mean(axis=0)
    # Rotation maximising sum <R l, w>: angle = atan2(sum l x w, sum l . w).
    cross = float(np.sum(local_c[:, 0] * wc[:, 1] - local_c[:, 1] * wc[:, 0]))
    dot = float(np.sum(local_c[:, 0] * wc[:, 0] + local_c[:, 1] * wc[:, 1]))
    ang = math.atan2(cross, dot)
    c, s = math.cos(ang), math.sin(ang)
    lm = local.mean(axis=0)
    wm = w.mean(axis=0)
    x = float(wm[0] - (c * lm[0] - s * lm[1]))
    y = float(wm[1] - (s * lm[0] + c * lm[1]))
    return x, y, ang


class PushTSimulator:
    """A private copy of gym-pusht's physics for rollouts (one per planner; not thread-safe)."""

    def __init__(self) -> None:
        import pymunk

        self._pymunk = pymunk
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0  # as the env: the block only moves while pushed
        walls = [((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506))]
        for a, b in walls:
            space.add(pymunk.Segment(space.static_body, a, b, 2))
        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.agent_shape = pymunk.Circle(self.agent, AGENT_RADIUS)
        space.add(self.agent, self.agent_shape)
        # gym-pusht's add_tee: mass 1, inertia = 2 * moment of the bar (the env passes vertices1 twice).
        inertia = 2.0 * pymunk.moment_for_poly(1.0, vertices=BAR_VERTS)
        self.block = pymunk.Body(1.0, inertia)
        s1 = pymunk.Poly(self.block, BAR_VERTS)
        s2 = pymunk.Poly(self.block, STEM_VERTS)
        self.block.center_of_gravity = (s1.center_of_gravity + s2.center_of_gravity) / 2
        space.add(self.block, s1, s2)
        self.space = space
        # The rollout hot path calls Chipmunk through pymunk's own cffi handles: pymunk's Python
        # wrappers (Vec2d per read, Space.step's bookkeeping for callbacks and deferred adds, which
        # this space never uses) cost ~4x the physics. Same calls, same floats: the clone stays exact
        # (tests/test_pusht.py::test_planner_prediction_matches_env).
        from pymunk._chipmunk import lib as cp

        self._cp = cp
        self._space_ptr = space._space
        self._agent_ptr = self.agent._body
        self._block_ptr = self.block._body

    def set_state(self, s: np.ndarray) -> None:
        """Clone a (10,) snapshot into the space (angle first, then position: pitfall 1)."""
        # Dropping and re-adding the agent shape clears cached contact arbiters of an earlier
        # rollout, so warm-starting cannot leak impulses from one candidate into the next.
        self.space.remove(self.agent_shape)
        self.space.add(self.agent_shape)
        b = self.block
        b.angle = float(s[6])
        b.position = (float(s[4]), float(s[5]))
        b.velocity = (float(s[7]), float(s[8]))
        b.angular_velocity = float(s[9])
        self.agent.position = (float(s[0]), float(s[1]))
        self.agent.velocity = (float(s[2]), float(s[3]))

    def get_state(self) -> np.ndarray:
        """The (10,) snapshot (layout: STATE_DIM)."""
        cp, a, b = self._cp, self._agent_ptr, self._block_ptr
        ap, av = cp.cpBodyGetPosition(a), cp.cpBodyGetVelocity(a)
        bp, bv = cp.cpBodyGetPosition(b), cp.cpBodyGetVelocity(b)
        return np.array([ap.x, ap.y, av.x, av.y, bp.x, bp.y, cp.cpBodyGetAngle(b), bv.x, bv.y,
                         cp.cpBodyGetAngularVelocity(b)], dtype=np.float64)

    def step(self, tx: float, ty: float) -> None:
        """One control step toward target (tx, ty): the env's PD law, same float operation order."""
        cp, agent, space = self._cp, self._agent_ptr, self._space_ptr
        v, p = cp.cpBodyGetVelocity(agent), cp.cpBodyGetPosition(agent)
        vx, vy, px, py = v.x, v.y, p.x, p.y
        for _ in range(N_SUBSTEPS):
            # A kinematic body keeps the velocity it is given, and Chipmunk moves it by exactly
            # p + v * dt (cpBodyUpdatePosition; its bias velocity stays 0), so the agent's state is
            # mirrored here in the same float operations instead of being read back every substep.
            ax = K_P * (tx - px) + K_V * (0.0 - vx)
            ay = K_P * (ty - py) + K_V * (0.0 - vy)
            vx, vy = vx + ax * DT, vy + ay * DT
            cp.cpBodySetVelocity(agent, (vx, vy))
            cp.cpSpaceStep(space, DT)
            px, py = px + vx * DT, py + vy * DT

    def block_pose(self) -> tuple[float, float, float]:
        cp, b = self._cp, self._block_ptr
        p = cp.cpBodyGetPosition(b)
        return p.x, p.y, cp.cpBodyGetAngle(b)


def t_polygon_world(x: float, y: float, ang: float) -> Any:
    import shapely.geometry as sg

    c, s = math.cos(ang), math.sin(ang)
    polys = []
    for vs in (BAR_VERTS, STEM_VERTS):
        pts = [(x + c * u - s * v, y + s * u + c * v) for u, v in vs]
        polys.append(sg.Polygon(pts))
    return sg.MultiPolygon(polys)
