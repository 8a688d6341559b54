"""Observation novelty: how far the observed state at each chunk start is from a policy's own rollouts.

Per chunk: the observation keys named in the fitted parameters (``params["keys"]``, each raveled, concatenated
in that order) form a vector x; z = (x − mean) / std with the reference's per-coordinate mean and std; the
chunk's score is the **mean Euclidean distance from z to its k nearest reference rows** (standardised units;
k = 5; the mean of k, not the k-th alone, so one stray reference row moves it by at most 1/k). Brute force in
numpy over the reference: ``fit`` keeps at most ``MAX_REFERENCE_ROWS`` = 4096 rows (a seeded uniform subsample
without replacement of all chunk starts when there are more), so a query costs one (N, d) distance pass
(~40 µs for N = 4096, d = 18) and the params stay bounded (N·d floats, rounded to 6 decimals).

Progress (stagnation): over a window of ``progress_window`` chunks the state moves ‖z_c − z_{c−P}‖; the
reference's median of the same movement is m. The chunk's stagnation is clip(1 − move / m, 0, 1): 0 when the
state moves at least as much as a typical reference window, 1 when it stands still.

Metrics (all 0.0 before any evidence, and always when unfitted):
  observation_novelty        running max over the episode of the moving mean of the last ``window`` (3) chunk
                             scores (a partial window at the start): a short burst, not a single chunk, alarms
  observation_novelty_mean   running mean of the chunk scores
  observation_stagnation     running max of the moving mean (``window``) of the stagnation values

A chunk whose observation lacks a key, has another size than fitted, or is not finite adds no evidence.
Guard core: numpy only.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from safecontract.proxy.monitors.base import ChunkView, FittedFamily, register
from safecontract.proxy.monitors.config import MonitorConfig

__all__ = [
    "MAX_REFERENCE_ROWS",
    "ObservationNovelty",
    "check_keys",
    "fitted_rows",
    "knn_mean_distance",
    "observation_vector",
    "standardise_stats",
    "subsample",
]

#: At most this many reference rows are kept by ``fit`` (seeded subsample): bounds the params and the query cost.
MAX_REFERENCE_ROWS = 4096
#: Decimals the standardised reference rows are stored with (their scale is 1: 1e-6 is far below any signal).
DECIMALS = 6
DEFAULT_K = 5
DEFAULT_WINDOW = 3
DEFAULT_PROGRESS_WINDOW = 5


def observation_vector(observation: Mapping[str, np.ndarray] | None, keys: Sequence[str],
                       dims: Sequence[int]) -> np.ndarray | None:
    """The (sum(dims),) float64 concatenation of ``observation[key].ravel()`` in ``keys`` order, or None when a
    key is missing, a value has another size than ``dims`` says, or a value is not finite (no evidence)."""
    if observation is None:
        return None
    parts = []
    for key, d in zip(keys, dims, strict=True):
        v = observation.get(key)
        if v is None:
            return None
        a = np.asarray(v, dtype=np.float64).ravel()
        if a.size != d:
            return None
        parts.append(a)
    x = np.concatenate(parts) if parts else np.empty(0)
    return x if np.isfinite(x).all() else None


def check_keys(observation_keys: Sequence[str] | None, episodes: Sequence[Sequence[ChunkView]]) -> list[str]:
    """The keys to fit on: the given ones, else those of the first view that carries an observation."""
    if observation_keys is not None:
        keys = [str(k) for k in observation_keys]
    else:
        first = next((v.observation for ep in episodes for v in ep if v.observation), None)
        keys = list(first) if first else []
    if not keys:
        raise ValueError("fitting an observation family needs observation keys (observation_keys=, or views "
                         "with ChunkView.observation)")
    return keys


def fitted_rows(episodes: Sequence[Sequence[ChunkView]],
                keys: Sequence[str]) -> tuple[list[int], list[list[np.ndarray | None]]]:
    """(dims, per episode its per-chunk vectors, None where a chunk gave no usable observation). dims: each
    key's size, from the first view that carries every key."""
    dims: list[int] | None = None
    for ep in episodes:
        for v in ep:
            obs = v.observation
            if obs is not None and all(k in obs for k in keys):
                dims = [int(np.asarray(obs[k]).size) for k in keys]
                break
        if dims is not None:
            break
    if dims is None:
        raise ValueError(f"no reference chunk carries all of the observation keys {list(keys)}")
    return dims, [[observation_vector(v.observation, keys, dims) for v in ep] for ep in episodes]


def standardise_stats(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) per column of (N, d) rows; a constant column gets std 1 (it then carries no scale)."""
    mean = rows.mean(axis=0)
    std = rows.std(axis=0)
    return mean, np.where(std > 1e-9 * np.maximum(1.0, np.abs(mean)), std, 1.0)


def subsample(n: int, limit: int, seed: int) -> np.ndarray:
    """Sorted row indices: all n when n <= limit, else ``limit`` drawn uniformly without replacement."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=limit, replace=False))


def knn_mean_distance(reference: np.ndarray, query: np.ndarray, k: int) -> tuple[float, np.ndarray]:
    """(mean Euclidean distance from ``query`` (d,) to its k nearest rows of ``reference`` (N, d), their
    indices (k',) with k' = min(k, N)), brute force."""
    d = np.sqrt(np.einsum("ij,ij->i", reference - query, reference - query))
    kk = min(int(k), d.size)
    idx = np.argpartition(d, kk - 1)[:kk] if kk < d.size else np.arange(d.size)
    return float(d[idx].mean()), idx


def _floats(a: np.ndarray) -> list[Any]:
    return np.round(np.asarray(a, dtype=np.float64), DECIMALS).tolist()


def _window_mean(window: deque[float]) -> float:
    return math.fsum(window) / len(window)


@register
class ObservationNovelty(FittedFamily):
    """k-NN distance of the standardised observation at each chunk start to the policy's own rollouts, and
    stagnation against their typical movement (module docstring). Unfitted (params None): reports 0.0."""

    name = "observation_novelty"
    metrics = ("observation_novelty", "observation_novelty_mean", "observation_stagnation")
    needs = frozenset({"observation"})

    def _load(self, params: Mapping[str, Any], dim: int) -> None:
        """Read and check the fitted params (a stored contract's: anything may be wrong with them)."""
        self._keys = tuple(str(k) for k in params["keys"])
        self._dims = tuple(int(d) for d in params["dims"])
        self._mean = np.asarray(params["mean"], dtype=np.float64)
        self._std = np.asarray(params["std"], dtype=np.float64)
        self._ref = np.asarray(params["reference"], dtype=np.float64)
        self._k = int(params.get("k", DEFAULT_K))
        self._window = int(params.get("window", DEFAULT_WINDOW))
        self._pwin = int(params.get("progress_window", DEFAULT_PROGRESS_WINDOW))
        move = params.get("progress_move")
        self._move = None if move is None else float(move)
        d = sum(self._dims)
        if (len(self._keys) != len(self._dims) or self._mean.shape != (d,) or self._std.shape != (d,)
                or self._ref.ndim != 2 or self._ref.shape[1] != d or self._ref.shape[0] < 1
                or not (self._std > 0).all() or self._k < 1 or self._window < 1 or self._pwin < 1):
            raise ValueError(f"shapes do not fit: keys {self._keys}, dims {self._dims}, "
                             f"reference {self._ref.shape}, k {self._k}, window {self._window}")

    def reset(self) -> None:
        self._n = 0
        self._sum = 0.0
        self._best = 0.0
        self._stag_best = 0.0
        if self._fitted:
            self._recent: deque[float] = deque(maxlen=self._window)
            self._stag_recent: deque[float] = deque(maxlen=self._window)
            self._past: deque[np.ndarray | None] = deque(maxlen=self._pwin + 1)

    def update(self, view: ChunkView) -> None:
        if not self._fitted:
            return
        x = observation_vector(view.observation, self._keys, self._dims)
        if x is None:
            self._past.append(None)   # a gap: no movement window may span it (as ``fit`` skips such pairs)
            return
        z = (x - self._mean) / self._std
        score, _ = knn_mean_distance(self._ref, z, self._k)
        self._n += 1
        self._sum += score
        self._recent.append(score)
        self._best = max(self._best, _window_mean(self._recent))
        self._past.append(z)
        if (self._move is not None and self._move > 0 and len(self._past) == self._pwin + 1
                and self._past[0] is not None):
            moved = float(np.linalg.norm(self._past[-1] - self._past[0]))
            self._stag_recent.append(min(1.0, max(0.0, 1.0 - moved / self._move)))
            self._stag_best = max(self._stag_best, _window_mean(self._stag_recent))

    def values(self) -> dict[str, float]:
        return {"observation_novelty": self._best,
                "observation_novelty_mean": self._sum / self._n if self._n else 0.0,
                "observation_stagnation": self._stag_best}

    @classmethod
    def fit(cls, episodes: Sequence[Sequence[ChunkView]], config: MonitorConfig, *,
            observation_keys: Sequence[str] | None = None, seed: int = 0) -> dict[str, Any] | None:
        """Reference from in-distribution rollouts: every usable chunk start (standardised with their own mean
        and std), subsampled to ``MAX_REFERENCE_ROWS``; the median movement over ``progress_window`` chunks."""
        keys = check_keys(observation_keys, episodes)
        dims, per_episode = fitted_rows(episodes, keys)
        rows = [x for ep in per_episode for x in ep if x is not None]
        if not rows:
            raise ValueError("no reference chunk gave a usable observation")
        table = np.stack(rows)
        mean, std = standardise_stats(table)
        z = (table - mean) / std
        keep = subsample(z.shape[0], MAX_REFERENCE_ROWS, seed)
        moves = []
        p = DEFAULT_PROGRESS_WINDOW
        for ep in per_episode:
            # consecutive usable chunks only (a gap would span more steps than the window says)
            for a, b in zip(ep, ep[p:], strict=False):
                if a is not None and b is not None:
                    moves.append(float(np.linalg.norm((b - a) / std)))
        return {"version": 1, "keys": list(keys), "dims": dims, "k": DEFAULT_K, "window": DEFAULT_WINDOW,
                "progress_window": p, "progress_move": float(np.median(moves)) if moves else None,
                "n_rows": int(z.shape[0]), "mean": mean.tolist(), "std": std.tolist(),
                "reference": _floats(z[keep])}
