"""Chunk consistency: how much a new chunk disagrees with what the previous chunk planned for the same steps.

The robot executes K_prev of the previous chunk's H_prev steps; its steps K_prev..H_prev−1 predicted the time
steps that the new chunk's steps 0..H_prev−K_prev−1 now predict again (aligned by time step). Over that
overlap, L = min(H_prev − K_prev, H) steps, the per-step disagreement is ‖a_prev[K_prev + j] − a_new[j]‖₂ (env
units, e.g. PushT px); per chunk its mean and its max over j < L. This is STAC-single / TIDE (single-sample
overlap discrepancy, ``shared/design/failure_prediction.md``): free, no extra inference, and the only
consistency signal a deterministic policy allows. A chunk without overlap (the first of an episode, or a
previous chunk executed to its end: H_prev = K_prev, as a policy that serves only its executed steps does)
adds no evidence.

Metrics (env units; 0.0 before any overlap):
  chunk_consistency_mean    running mean over the chunks with overlap of their mean disagreement
  chunk_consistency_max     running max of the per-chunk max disagreement
  chunk_consistency_recent  mean of the per-chunk mean disagreement over the last ``RECENT`` (3) chunks with
                            overlap (fewer at the start): what the policy does now, not what it did

Guard core: numpy only; no fitted parameters.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from safecontract.proxy.monitors.base import ChunkView, MonitorFamily, register

__all__ = ["RECENT", "ChunkConsistency", "overlap_disagreement"]

#: Chunks (with overlap) the ``chunk_consistency_recent`` window spans.
RECENT = 3


def overlap_disagreement(previous_raw: np.ndarray, previous_executed: int, raw: np.ndarray) -> np.ndarray:
    """(L,) per-step ‖previous_raw[previous_executed + j] − raw[j]‖₂ over the overlap, L = min(H' − K', H) (may
    be 0). previous_raw: (H', D); raw: (H, D); env units."""
    prev = np.asarray(previous_raw, dtype=np.float64)
    new = np.asarray(raw, dtype=np.float64)
    k = max(0, int(previous_executed))
    n = max(0, min(prev.shape[0] - k, new.shape[0]))
    if n == 0:
        return np.empty(0)
    diff = prev[k:k + n] - new[:n]
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


@register
class ChunkConsistency(MonitorFamily):
    """Disagreement of consecutive chunks over their overlapping time steps (module docstring)."""

    name = "chunk_consistency"
    metrics = ("chunk_consistency_mean", "chunk_consistency_max", "chunk_consistency_recent")
    needs = frozenset({"chunks", "tail"})

    def reset(self) -> None:
        self._n = 0
        self._sum = 0.0
        self._max = 0.0
        self._recent: deque[float] = deque(maxlen=RECENT)
        self._values = self._collect()

    def update(self, view: ChunkView) -> None:
        prev = view.previous_raw
        if prev is None or prev.shape[0] <= view.previous_executed:   # no tail left to compare (checked first:
            return                                                    # the common case of H = K costs nothing)
        d = overlap_disagreement(prev, view.previous_executed, view.raw)
        if d.size == 0 or not np.isfinite(d).all():   # no overlap, or a raw chunk the guard will hold
            return
        m = float(d.mean())
        self._n += 1
        self._sum += m
        self._max = max(self._max, float(d.max()))
        self._recent.append(m)
        self._values = self._collect()

    def values(self) -> dict[str, float]:
        return self._values   # built when evidence arrives, not on every read

    def _collect(self) -> dict[str, float]:
        return {"chunk_consistency_mean": self._sum / self._n if self._n else 0.0,
                "chunk_consistency_max": self._max,
                "chunk_consistency_recent": math.fsum(self._recent) / len(self._recent) if self._recent else 0.0}
