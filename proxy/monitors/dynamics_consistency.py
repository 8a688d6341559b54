"""Dynamics consistency: the residual of how the world answers the policy, between two chunk requests.

What the proxy sees per transition: the observation o_t at a chunk's request, the K actions the policy asked
the robot to execute of that chunk, a_t..a_{t+K−1} (``view.previous_raw[:view.previous_executed]`` seen from the
next chunk: the raw actions, which the robot executed as they are in ``monitor`` mode; an enforcing mode may
have changed some), and the next chunk's observation o_{t+K}. ``fit`` builds, from the policy's own
in-distribution rollouts, a k-NN regression of the displacement y = o_{t+K} − o_t from the feature
u = [standardised o_t, standardised actions flattened (K·D, each of the K·D columns with its reference mean /
std)]; K is the reference's executed count
(its most common one); a transition with another K (an episode's truncated last chunk) is skipped.
Actions are taken relative to the robot's state at the chunk's request (``a_j − view.state``, ``"relative"``
in the params) when every reference chunk carries a (D,) state: an action is a target position, and how far
the robot moves depends on the target's offset from where it is, not on where it is; the observation part of u
still says where. Without a state the absolute actions are used.

Per transition: ŷ = the mean y of the k = 5 nearest reference features (Euclidean in u), and the score is
‖(y − ŷ) / s‖₂ with s the reference displacements' per-coordinate std (standardised units). The reference keeps
at most ``MAX_REFERENCE_ROWS`` = 4096 transitions (a seeded uniform subsample when there are more), brute force
in numpy: one (N, d_u) pass per chunk.

Metrics (0.0 before the first transition, and always when unfitted):
  dynamics_residual        running max over the episode of the moving mean of the last ``window`` (3) transition
                           scores (partial at the start; 3 chunks = 12 steps at K = 4, the design note's probe)
  dynamics_residual_mean   running mean of the transition scores

A chunk whose observation is unusable (missing key, other size, not finite) adds no transition and breaks the
chain: the next transition starts from the next usable observation. Guard core: numpy only.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from safecontract.proxy.monitors.base import ChunkView, FittedFamily, register
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.monitors.observation_novelty import (
    DECIMALS,
    MAX_REFERENCE_ROWS,
    check_keys,
    fitted_rows,
    knn_mean_distance,
    observation_vector,
    standardise_stats,
    subsample,
)

__all__ = ["DynamicsConsistency", "transitions"]

DEFAULT_K = 5
DEFAULT_WINDOW = 3


def _state(state: np.ndarray | None, dim: int) -> np.ndarray | None:
    """The robot's state as a finite (D,) float64 vector, else None."""
    if state is None:
        return None
    s = np.asarray(state, dtype=np.float64).ravel()
    return s if s.shape == (dim,) and np.isfinite(s).all() else None


def transitions(episode: Sequence[ChunkView], vectors: Sequence[np.ndarray | None],
                relative: bool = False) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(o_t (d,), executed actions (K, D), o_{t+K} (d,)) for every pair of consecutive chunks whose observations
    are both usable (``vectors``: the episode's per-chunk observation vectors, None = unusable); relative: the
    actions minus the chunk's ``state`` (every view must carry one)."""
    out = []
    for c in range(1, len(episode)):
        a, b = vectors[c - 1], vectors[c]
        if a is not None and b is not None:
            view = episode[c - 1]
            acts = np.asarray(view.executed, dtype=np.float64)
            out.append((a, acts - np.asarray(view.state, dtype=np.float64).ravel() if relative else acts, b))
    return out


@register
class DynamicsConsistency(FittedFamily):
    """k-NN regression residual of the observation displacement over one executed chunk (module docstring).
    Unfitted (params None): reports 0.0."""

    name = "dynamics_consistency"
    metrics = ("dynamics_residual", "dynamics_residual_mean")
    needs = frozenset({"observation", "chunks"})

    def _load(self, params: Mapping[str, Any], dim: int) -> None:
        """Read and check the fitted params (a stored contract's: anything may be wrong with them)."""
        self._keys = tuple(str(k) for k in params["keys"])
        self._dims = tuple(int(d) for d in params["dims"])
        self._steps = int(params["steps"])
        self._o_mean = np.asarray(params["obs_mean"], dtype=np.float64)
        self._o_std = np.asarray(params["obs_std"], dtype=np.float64)
        self._a_mean = np.asarray(params["action_mean"], dtype=np.float64)
        self._a_std = np.asarray(params["action_std"], dtype=np.float64)
        self._y_std = np.asarray(params["displacement_std"], dtype=np.float64)
        self._u = np.asarray(params["features"], dtype=np.float64)
        self._y = np.asarray(params["displacements"], dtype=np.float64)
        self._k = int(params.get("k", DEFAULT_K))
        self._window = int(params.get("window", DEFAULT_WINDOW))
        self._relative = bool(params.get("relative", False))
        d, f = sum(self._dims), self._steps * dim
        if (len(self._keys) != len(self._dims) or self._o_mean.shape != (d,) or self._o_std.shape != (d,)
                or self._a_mean.shape != (f,) or self._a_std.shape != (f,) or self._y_std.shape != (d,)
                or self._u.ndim != 2 or self._u.shape[1] != d + f or self._u.shape[0] < 1
                or self._y.shape != (self._u.shape[0], d) or self._k < 1 or self._window < 1
                or not ((self._o_std > 0).all() and (self._a_std > 0).all() and (self._y_std > 0).all())):
            raise ValueError(f"shapes do not fit action dim {dim}: keys {self._keys}, "
                             f"dims {self._dims}, steps {self._steps}, features {self._u.shape}, "
                             f"displacements {self._y.shape}")

    def reset(self) -> None:
        self._n = 0
        self._sum = 0.0
        self._best = 0.0
        self._prev: np.ndarray | None = None   # the previous chunk's usable observation vector (raw units)
        self._prev_state: np.ndarray | None = None   # and the robot's state with it (relative actions)
        if self._fitted:
            self._recent: deque[float] = deque(maxlen=self._window)

    def score(self, before: np.ndarray, actions: np.ndarray, after: np.ndarray) -> float:
        """One transition's standardised residual: before / after (d,) raw observation vectors, actions (K, D)
        (relative to the state already, when the params say ``relative``)."""
        u = np.concatenate(((before - self._o_mean) / self._o_std,
                            (np.asarray(actions, dtype=np.float64).ravel() - self._a_mean) / self._a_std))
        _, idx = knn_mean_distance(self._u, u, self._k)
        predicted = self._y[idx].mean(axis=0)
        return float(np.linalg.norm((after - before) / self._y_std - predicted))

    def update(self, view: ChunkView) -> None:
        if not self._fitted:
            return
        x = observation_vector(view.observation, self._keys, self._dims)
        prev, self._prev = self._prev, x
        prev_state, self._prev_state = self._prev_state, _state(view.state, self.dim)
        if x is None or prev is None or view.previous_raw is None or view.previous_executed != self._steps:
            return
        executed = np.asarray(view.previous_raw, dtype=np.float64)[:self._steps]
        if executed.shape != (self._steps, self.dim) or not np.isfinite(executed).all():
            return
        if self._relative:
            if prev_state is None:
                return
            executed = executed - prev_state
        s = self.score(prev, executed, x)
        self._n += 1
        self._sum += s
        self._recent.append(s)
        self._best = max(self._best, math.fsum(self._recent) / len(self._recent))

    def values(self) -> dict[str, float]:
        return {"dynamics_residual": self._best,
                "dynamics_residual_mean": self._sum / self._n if self._n else 0.0}

    @classmethod
    def fit(cls, episodes: Sequence[Sequence[ChunkView]], config: MonitorConfig, *,
            observation_keys: Sequence[str] | None = None, seed: int = 0) -> dict[str, Any] | None:
        """The k-NN regression's reference transitions from in-distribution rollouts (module docstring):
        standardisation stats of observations, actions and displacements, and at most ``MAX_REFERENCE_ROWS``
        (feature, standardised displacement) rows."""
        keys = check_keys(observation_keys, episodes)
        dims, vectors = fitted_rows(episodes, keys)
        relative = all(_state(v.state, np.asarray(v.executed).shape[-1]) is not None for ep in episodes for v in ep)
        trans = [t for ep, vec in zip(episodes, vectors, strict=True) for t in transitions(ep, vec, relative)]
        if not trans:
            raise ValueError("no reference transition: each needs two consecutive chunks with usable observations")
        steps = Counter(t[1].shape[0] for t in trans).most_common(1)[0][0]
        trans = [t for t in trans if t[1].shape[0] == steps]
        before = np.stack([t[0] for t in trans])
        acts = np.stack([t[1].ravel() for t in trans])
        disp = np.stack([t[2] - t[0] for t in trans])
        o_mean, o_std = standardise_stats(before)
        a_mean, a_std = standardise_stats(acts)
        y_std = standardise_stats(disp)[1]
        u = np.concatenate(((before - o_mean) / o_std, (acts - a_mean) / a_std), axis=1)
        keep = subsample(u.shape[0], MAX_REFERENCE_ROWS, seed)
        return {"version": 1, "keys": list(keys), "dims": dims, "steps": int(steps), "relative": relative,
                "k": DEFAULT_K,
                "window": DEFAULT_WINDOW, "n_transitions": int(u.shape[0]),
                "obs_mean": o_mean.tolist(), "obs_std": o_std.tolist(),
                "action_mean": a_mean.tolist(), "action_std": a_std.tolist(), "displacement_std": y_std.tolist(),
                "features": np.round(u[keep], DECIMALS).tolist(),
                "displacements": np.round(disp[keep] / y_std, DECIMALS).tolist()}
