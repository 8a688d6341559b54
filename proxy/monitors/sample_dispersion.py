"""Sample dispersion: how much a stochastic policy's answers to the *same* observation disagree.

With ``samples: N`` (a contract's ``metadata["samples"]`` or ``safecontract proxy --samples N``) the proxy asks the
policy server for N chunks of each observation (the robot's connection plus N − 1 extra ones, in parallel;
``proxy/service/samples.py``) and hands them to the guard as ``ChunkView.samples``: an (N, H, D) float64 array,
``samples[0]`` the chunk the robot got (the raw one), a missing sample (late, failed) a row of NaN. Without
samples (N = 1, the default) the family is idle: nothing is computed.

Both per-chunk statistics measure positions in units of a per-joint scale ``s`` (D,): the monitors' velocity
limit ``config.max_delta`` (the contract's soft ``max_delta``: one step's largest motion) where it is finite and
> 0, else the stall threshold ``config.stall_threshold`` (the smallest motion counted as motion), else 1.

``sample_dispersion_entropy`` (FIPER's action-chunk entropy): per time step h and joint d, the n received
samples' positions ``floor(x / s_d)`` are binned and the Shannon entropy of the bin counts is divided by
log n; the chunk's value is the mean over (h, d), in [0, 1]: 0 = every sample in one bin (a deterministic
policy), 1 = every sample in a bin of its own. NaN with fewer than 2 received samples.

``sample_dispersion_mmd`` (STAC's temporal consistency): the squared maximum mean discrepancy between the
previous chunk's sample set and this chunk's, on the time steps both plan (the previous chunk's unexecuted
rows K'..H'−1 against this chunk's rows 0..L−1, L = min(H' − K', H)), each sample a vector of L·D scaled
positions, Gaussian kernel k(x, y) = exp(−‖(x − y) / s‖² / (2L)) (bandwidth fixed by the scale: a mean
disagreement of one step's largest motion per coordinate gives k = e^(−1/2); no median heuristic, which would
make the value blind to how far apart the sets are), the biased V-statistic mean K_XX + mean K_YY − 2 mean K_XY,
in [0, 2]. NaN at an episode's first chunk, without overlap (every chunk executed to its end), or when either
set has no received sample. A deterministic policy gives 2 − 2·exp(−rms²/2) of its consecutive chunks'
disagreement, ~0 when it keeps to its plan.

Metrics (episode, oriented higher = more failure-like; 0.0 before any evidence):
  sample_dispersion_entropy_max / _mean   running max / mean over the chunks with a finite entropy
  sample_dispersion_mmd_max / _mean       running max / mean over the chunks with a finite MMD²

Guard core: numpy only; no fitted parameters.
"""

from __future__ import annotations

import math

import numpy as np

from safecontract.proxy.monitors.base import ChunkView, MonitorFamily, register
from safecontract.proxy.monitors.config import MonitorConfig

__all__ = ["MAX_SAMPLES", "SampleDispersion", "chunk_dispersion", "dispersion_scale", "sample_entropy", "sample_mmd"]

#: The most samples per observation (``samples: N``: the proxy's ``--samples``, a contract's ``metadata["samples"]``,
#: the experiment's ``--samples``): N − 1 extra upstream connections per robot session, each one more inference.
MAX_SAMPLES = 16


def dispersion_scale(config: MonitorConfig, dim: int) -> np.ndarray:
    """(D,) the per-joint position scale (module docstring): finite positive ``max_delta``, else the stall
    threshold, else 1."""
    md = np.broadcast_to(np.asarray(config.max_delta, dtype=np.float64), (dim,))
    fallback = config.stall_threshold if config.stall_threshold > 0 else 1.0
    return np.where(np.isfinite(md) & (md > 0), md, fallback).astype(np.float64)


def _received(samples: np.ndarray) -> np.ndarray:
    """The samples (rows of an (N, H, D) array) that are finite throughout: (n, H, D)."""
    flat = samples.reshape(samples.shape[0], -1)
    return samples[np.isfinite(flat).all(axis=1)]


def sample_entropy(samples: np.ndarray, scale: np.ndarray) -> float:
    """Normalised binned entropy in [0, 1] of one chunk's samples (N, H, D); NaN with < 2 received."""
    x = _received(np.asarray(samples, dtype=np.float64))
    n = x.shape[0]
    if n < 2:
        return math.nan
    bins = np.floor(x / scale)                                   # (n, H, D)
    # c_i = how many samples share sample i's bin, per (h, d); H = -sum_b p_b log p_b = -(1/n) sum_i log(c_i / n)
    counts = (bins[:, None] == bins[None, :]).sum(axis=1)        # (n, H, D)
    return float(-np.log(counts / n).mean(axis=0).mean() / math.log(n))


def sample_mmd(previous: np.ndarray, previous_executed: int, samples: np.ndarray, scale: np.ndarray) -> float:
    """MMD² (module docstring) between the previous chunk's samples (N', H', D) over its rows K'.. and this
    chunk's samples (N, H, D) over the rows both plan; NaN without overlap or without received samples."""
    prev = np.asarray(previous, dtype=np.float64)
    cur = np.asarray(samples, dtype=np.float64)
    k = max(0, int(previous_executed))
    length = min(prev.shape[1] - k, cur.shape[1])
    if length <= 0:
        return math.nan
    x = _received(prev[:, k:k + length]) / scale
    y = _received(cur[:, :length]) / scale
    if x.shape[0] == 0 or y.shape[0] == 0:
        return math.nan
    x = x.reshape(x.shape[0], -1)
    y = y.reshape(y.shape[0], -1)

    def mean_kernel(a: np.ndarray, b: np.ndarray) -> float:
        diff = a[:, None, :] - b[None, :, :]    # direct differences (N <= 16): no cancellation at large positions
        return float(np.exp(-np.einsum("ijk,ijk->ij", diff, diff) / (2.0 * length)).mean())

    return max(0.0, mean_kernel(x, x) + mean_kernel(y, y) - 2.0 * mean_kernel(x, y))


def chunk_dispersion(samples: np.ndarray, previous: np.ndarray | None, previous_executed: int,
                     scale: np.ndarray) -> dict[str, float]:
    """``{"sample_dispersion_mmd", "sample_dispersion_entropy"}`` of one chunk (NaN = no evidence): what the
    proxy reports per chunk (``safety["samples"]``) and what the family accumulates."""
    mmd = math.nan if previous is None else sample_mmd(previous, previous_executed, samples, scale)
    return {"sample_dispersion_mmd": mmd, "sample_dispersion_entropy": sample_entropy(samples, scale)}


@register
class SampleDispersion(MonitorFamily):
    """Dispersion of the N samples of each chunk (module docstring); idle without samples."""

    name = "sample_dispersion"
    metrics = ("sample_dispersion_entropy_max", "sample_dispersion_entropy_mean",
               "sample_dispersion_mmd_max", "sample_dispersion_mmd_mean")
    needs = frozenset({"chunks", "samples"})

    def reset(self) -> None:
        self._scale = dispersion_scale(self.config, self.dim)
        self._prev: np.ndarray | None = None
        self._stats = {"entropy": [0, 0.0, 0.0], "mmd": [0, 0.0, 0.0]}   # n, sum, max
        self._values = self._collect()
        #: the last chunk's ``chunk_dispersion`` (None before any chunk with samples)
        self.last: dict[str, float] | None = None

    def update(self, view: ChunkView) -> None:
        samples = view.samples
        if samples is None or samples.ndim != 3 or samples.shape[2] != self.dim:
            self._prev = None   # a chunk without samples breaks the chain: no MMD for the next one
            return
        prev = self._prev if view.previous_raw is not None else None
        last = chunk_dispersion(samples, prev, view.previous_executed, self._scale)
        self.last = last
        self._prev = samples
        changed = False
        for key, value in (("entropy", last["sample_dispersion_entropy"]), ("mmd", last["sample_dispersion_mmd"])):
            if math.isfinite(value):
                st = self._stats[key]
                st[0] += 1
                st[1] += value
                st[2] = max(st[2], value)
                changed = True
        if changed:
            self._values = self._collect()

    def values(self) -> dict[str, float]:
        return self._values

    def _collect(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for key in ("entropy", "mmd"):
            n, total, worst = self._stats[key]
            out[f"sample_dispersion_{key}_max"] = float(worst)
            out[f"sample_dispersion_{key}_mean"] = total / n if n else 0.0
        return out
