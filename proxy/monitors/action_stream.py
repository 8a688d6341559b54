"""The action-stream family: the founding paper's per-episode metrics of the executed steps, and corrected ones.

A new monitor is a family of its own (``base.py`` says how). A new metric of *this* family, which
shares its accumulators and its compiled kernel:
  1. its name in ``CORRECTED_METRICS`` (or ``PAPER_METRICS``) below, its definition in this docstring;
  2. any new additive accumulator in ``Acc`` (the one slot layout) and its value in ``_finish()``;
  3. its per-step contribution offline in ``episode_metrics`` (the literal reference), incrementally in
     ``StreamingMonitors.update_valid`` (only the new steps, from the remembered tail; raise
     ``MonitorConfig.history`` if it looks further back) and in ``action_stream_numba.monitors_kernel``;
     any threshold goes in ``config.py`` (``MonitorConfig`` field + ``from_dict``/``to_dict``);
  4. a hand-computed test in ``tests/test_monitors.py``; the streaming == offline and compiled == numpy
     property tests run over ``ALL_METRICS`` and cover it.

Every metric is a function of an episode's action stream ``A`` of shape ``(T, D)`` in env units
(PushT pixels, ALOHA radians / normalised gripper), with ``Δa_t = a_t − a_{t−1}``. All metrics are
oriented so that **higher = more failure-like** (the orientation the paper used for its AUROC table),
so that a monitor-selection AUROC is never silently flipped.

Paper definitions (``PAPER_METRICS``; exact semantics of the paper's code, algorithms.md §4):

``reversal_rate``        #{(t, j): sign(Δa_{t+1,j}) ≠ sign(Δa_{t,j})} / max(T−2, 1); zeros are a sign of their own
                         (+1 → 0 is a change). Not divided by D: range [0, D]. 0 if T < 3.
``jerk_mean``            mean over t ≥ 3 of J_t = max_j |a_t − 3a_{t−1} + 3a_{t−2} − a_{t−3}| (no dt scaling).
``momentum_coherence``   −min over t ≥ w of cos(m_t, c_t), m_t = (a_{t−1} − a_{t−w})/(w−1), c_t = Δa_t, w = 5;
                         cos := 1 when ‖m_t‖ < 1e-8 or ‖c_t‖ < 1e-8. Range [−1, 1].
``spectral_energy``      1 − mean over windows of SER, SER = Σ_{k<c, j} E_kj / (Σ_{k, j} E_kj + 1e-10) with
                         E = |rfft(hann(W) ⊙ A[t−W+1..t])|², W = 32, c = max(1, int((W//2+1)·0.25)) = 4,
                         DC kept, energy summed over joints.
``total_variation``      Σ_{t, j} |Δa_{t,j}| (a sum: grows with T).
``velocity_violations``  #{t ≥ 1: ∃j |Δa_{t,j}| > max_delta_j} (a count).
``stall_rate``           run counter r over m_t = ‖Δa_t‖₂, t ≥ 1: r ← r+1 if m_t < τ else 0; step t is stalled iff
                         r ≥ W (W = 10); rate = #stalled steps / T (T counts the first step).
``jerk_violations``      #{t ≥ 3: J_t > jerk_limit} (a count).

Corrected definitions (``CORRECTED_METRICS``), each fixing a documented flaw of the paper's:

``reversal_fraction``          reversals / opportunities over (step, joint) pairs, ignoring zero deltas (|Δ| ≤
                               ``reversal_deadband``): per joint, each non-zero delta is compared with the previous
                               non-zero delta of that joint. Range [0, 1]. 0 when there is no opportunity.
``spectral_energy_nodc``       mean over windows of the per-joint high-frequency energy fraction Σ_{k≥c} E / Σ_{k≥1} E
                               of the mean-removed, Hann-windowed signal (DC bin excluded), averaged over the joints
                               that move within the window (a still joint has no spectrum and is skipped; a window
                               with no moving joint scores 0). Range [0, 1]. Independent of workspace position.
``total_variation_per_step``   total_variation / (T − 1): mean L1 step size, units/step.
``velocity_violation_rate``    velocity_violations / (T − 1).
``jerk_violation_rate``        jerk_violations / (T − 3).
``jerk_rms``                   sqrt(mean J_t²).

Baseline (``BASELINE_METRICS``): ``episode_length`` = T. Not a health monitor: when failures are time-outs it predicts
the outcome perfectly, which is why monitor selection warns when it does about as well as the best monitor.

Too few steps: a metric that needs more steps than the episode has reports its **no-evidence value**, the least
failure-like value it can take (0 for all, −1 for ``momentum_coherence``), so every value is a finite float.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from enum import IntEnum
from typing import Any

import numpy as np

from safecontract.proxy import jit
from safecontract.proxy.monitors.base import ChunkView, MonitorFamily, register
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.monitors.spectral import SpectralKernel, spectral_window_scores

__all__ = [
    "ACC_RECORD",
    "ALL_METRICS",
    "BASELINE_METRICS",
    "CORRECTED_METRICS",
    "PAPER_METRICS",
    "Acc",
    "ActionStream",
    "MonitorConfig",
    "StreamingMonitors",
    "episode_metrics",
]

PAPER_METRICS: tuple[str, ...] = (
    "reversal_rate",
    "jerk_mean",
    "momentum_coherence",
    "spectral_energy",
    "total_variation",
    "velocity_violations",
    "stall_rate",
    "jerk_violations",
)
CORRECTED_METRICS: tuple[str, ...] = (
    "reversal_fraction",
    "spectral_energy_nodc",
    "total_variation_per_step",
    "velocity_violation_rate",
    "jerk_violation_rate",
    "jerk_rms",
)
BASELINE_METRICS: tuple[str, ...] = ("episode_length",)
ALL_METRICS: tuple[str, ...] = PAPER_METRICS + CORRECTED_METRICS + BASELINE_METRICS
#: The family's registry name (what ``action_stream_numba.COMPUTES`` declares).
FAMILY = "action_stream"

# Thresholds of the paper's code (algorithms.md §3–4) that are not task parameters.
_COHERENCE_EPS = 1e-8


def _check_actions(actions: Any, dim: int | None = None) -> np.ndarray:
    """Validate an action array: 2-D (T, D), finite, numeric → float64 (copy only when needed)."""
    a = np.asarray(actions)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"actions must be numeric, got dtype {a.dtype}")
    if a.ndim != 2:
        raise ValueError(f"actions must be 2-D (T, D), got shape {a.shape}")
    if dim is not None and a.shape[1] != dim:
        raise ValueError(f"actions have {a.shape[1]} joints, expected {dim}")
    if a.shape[1] == 0:
        raise ValueError("actions must have at least one joint (D >= 1)")
    a = a.astype(np.float64, copy=False)
    if not np.isfinite(a).all():
        raise ValueError("actions contain NaN or Inf")
    return a


def _jerk_exceeds(j: np.ndarray, jmax: np.ndarray, limit: float | tuple[float, ...]) -> np.ndarray:
    """(N,) bool: jerk violation per step. j: (N, D) third differences, jmax: (N,) L∞ of j."""
    if isinstance(limit, tuple):
        return (np.abs(j) > np.asarray(limit)).any(axis=1)
    return jmax > limit  # the paper's test on the L∞ jerk


#: The additive per-episode state every metric is finished from: one float64 slot per member, in this order
#: (counts are whole numbers). The only definition of the layout: the numpy paths index the (len(Acc),)
#: array by member, and the compiled kernel reads the same memory as one ``ACC_RECORD`` by field name.
Acc = IntEnum("Acc", ["rev", "jerk_sum", "jerk_sq", "jerk_viol", "coh_min", "coh_n", "ser_sum", "hf_sum", "ser_n",
                      "tv", "vel", "stall", "revf", "revf_n"], start=0)
#: ``Acc`` as a numpy record (one float64 field per slot, same offsets): ``acc.view(ACC_RECORD)`` is the
#: (1,) record array the compiled kernel takes. Its fields are part of the kernel's numba signature, so
#: numba's on-disk cache (keyed on the kernel's own file) never serves code compiled for another layout.
ACC_RECORD = np.dtype([(slot.name, np.float64) for slot in Acc])


def _new_accumulators() -> np.ndarray:
    """(len(Acc),) zeros, except the running minimum of the coherence (+inf)."""
    acc = np.zeros(len(Acc))
    acc[Acc.coh_min] = math.inf
    return acc


def _finish(n: int, accumulators: np.ndarray) -> dict[str, float]:
    """Metric values from step count ``n`` and the additive accumulators (shared by offline and streaming)."""
    # One unpack, named as the ``Acc`` slots in their order (checked at import, below): per-member enum
    # lookups cost a microsecond per chunk on the guard's hot path.
    rev, jerk_sum, jerk_sq, jerk_viol, coh_min, coh_n, ser_sum, hf_sum, ser_n, tv, vel, stall, revf, revf_n = (
        accumulators.tolist())
    n_jerk = max(n - 3, 0)
    n_delta = max(n - 1, 0)
    return {
        "reversal_rate": rev / max(n - 2, 1) if n >= 3 else 0.0,
        "jerk_mean": jerk_sum / n_jerk if n_jerk else 0.0,
        "momentum_coherence": -coh_min if coh_n else -1.0,
        "spectral_energy": 1.0 - ser_sum / ser_n if ser_n else 0.0,
        "total_variation": tv,
        "velocity_violations": vel,
        "stall_rate": stall / n if n else 0.0,
        "jerk_violations": jerk_viol,
        "reversal_fraction": revf / revf_n if revf_n else 0.0,
        "spectral_energy_nodc": hf_sum / ser_n if ser_n else 0.0,
        "total_variation_per_step": tv / n_delta if n_delta else 0.0,
        "velocity_violation_rate": vel / n_delta if n_delta else 0.0,
        "jerk_violation_rate": jerk_viol / n_jerk if n_jerk else 0.0,
        "jerk_rms": math.sqrt(jerk_sq / n_jerk) if n_jerk else 0.0,
        "episode_length": float(n),
    }


# _finish's unpack must name the slots in Acc's order: its first locals after (n, accumulators) are that unpack.
if _finish.__code__.co_varnames[2:2 + len(Acc)] != tuple(slot.name for slot in Acc):
    raise ImportError(f"_finish unpacks {_finish.__code__.co_varnames[2:2 + len(Acc)]}, "
                      f"Acc is {tuple(slot.name for slot in Acc)}: keep them in one order")


def episode_metrics(actions: Any, config: MonitorConfig | None = None) -> dict[str, float]:
    """All metrics (``ALL_METRICS``) of one episode, computed offline from the whole stream.

    actions: (T, D) finite numbers, env units, row t = action executed at step t (T may be 0).
    Returns ``{name: float}``, every value finite and oriented higher = more failure-like.
    This is the reference implementation (literal definitions, whole-array numpy); ``StreamingMonitors``
    must agree with it on every chunking.
    """
    cfg = config or MonitorConfig()
    a = _check_actions(actions)
    t_len, dim = a.shape
    cfg.check_dim(dim)
    acc = _new_accumulators()

    d = np.diff(a, axis=0)                                                      # (T−1, D)
    if t_len >= 2:
        acc[Acc.tv] = float(np.abs(d).sum())
        acc[Acc.vel] = int((np.abs(d) > np.asarray(cfg.max_delta)).any(axis=1).sum())
        # Stall: the paper's run counter, literally (one pass over T−1 movements).
        move = np.sqrt(np.einsum("ij,ij->i", d, d))      # ‖Δa_t‖₂, the same rounding as the streaming path
        r = stalled = 0
        for m in move:
            r = r + 1 if m < cfg.stall_threshold else 0
            stalled += r >= cfg.stall_window
        acc[Acc.stall] = int(stalled)
        # Corrected reversal: per joint, compare each non-zero delta sign with the previous non-zero one.
        s = np.where(np.abs(d) > cfg.reversal_deadband, np.sign(d), 0.0)
        for j in range(dim):
            nz = s[:, j][s[:, j] != 0]
            acc[Acc.revf] += int((nz[1:] != nz[:-1]).sum())
            acc[Acc.revf_n] += max(nz.size - 1, 0)
    if t_len >= 3:
        sg = np.sign(d)
        acc[Acc.rev] = float((sg[1:] != sg[:-1]).sum())
    if t_len >= 4:
        j3 = np.diff(a, n=3, axis=0)                      # a_t − 3a_{t−1} + 3a_{t−2} − a_{t−3}
        jm = np.abs(j3).max(axis=1)
        acc[Acc.jerk_sum] = float(jm.sum())
        acc[Acc.jerk_sq] = float((jm * jm).sum())
        acc[Acc.jerk_viol] = int(_jerk_exceeds(j3, jm, cfg.jerk_limit).sum())
    w = cfg.momentum_window
    if t_len > w:
        mom = (a[w - 1:-1] - a[:-w]) / (w - 1)
        cur = a[w:] - a[w - 1:-1]
        nm, nc = np.linalg.norm(mom, axis=1), np.linalg.norm(cur, axis=1)
        small = (nm < _COHERENCE_EPS) | (nc < _COHERENCE_EPS)
        cos = np.where(small, 1.0, (mom * cur).sum(axis=1) / np.where(small, 1.0, nm * nc))
        acc[Acc.coh_min], acc[Acc.coh_n] = float(cos.min()), int(cos.size)
    sw = cfg.spectral_window
    if t_len >= sw:
        windows = np.lib.stride_tricks.sliding_window_view(a, sw, axis=0)     # (T−W+1, D, W)
        ser, hf = spectral_window_scores(windows, cfg)
        acc[Acc.ser_sum], acc[Acc.hf_sum], acc[Acc.ser_n] = float(ser.sum()), float(hf.sum()), int(ser.size)
    return _finish(t_len, acc)


class StreamingMonitors:
    """All metrics of ``episode_metrics``, updated one chunk at a time in O(K·D) per chunk (W, w constant).

    State: the last ``config.history`` actions (a tail of at most max(3, w, W) rows), additive
    accumulators, the stall run counter and the last non-zero delta sign per joint. Each update computes
    only the new steps' contributions from [remembered tail + new chunk]; the history is never recomputed.
    Values equal the offline ones on the concatenated stream (counts exactly, sums to rounding: additions
    happen in a different order).
    """

    def __init__(self, config: MonitorConfig | None, dim: int, *, backend: str = "auto") -> None:
        """config: thresholds (None = defaults); dim: number of joints D; backend: see ``safecontract.proxy.jit``
        (the compiled kernel keeps the same state, so the two paths may alternate between chunks)."""
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
            raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
        self.config = config or MonitorConfig()
        self.dim = int(dim)
        self.config.check_dim(self.dim)
        self._max_delta = np.asarray(self.config.max_delta, dtype=np.float64)
        self._spectral = SpectralKernel(self.config)
        self.backend = jit.select(backend)
        self._compiled_args: tuple[np.ndarray, ...] | None = None
        self._run_buf = np.zeros(1, dtype=np.int64)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: forget the history and all accumulators."""
        self._n = 0
        self._tail = np.empty((0, self.dim))
        self._run = 0                                   # stall run counter r
        self._last_sign = np.zeros(self.dim)            # last non-zero delta sign per joint (0 = none yet)
        self._acc = _new_accumulators()
        self._acc_record = self._acc.view(ACC_RECORD)       # the same memory, as the compiled kernel reads it
        self._spectral_state = np.zeros(2, dtype=np.int64)  # compiled path: (slides, valid); 0 = restart

    @property
    def n_steps(self) -> int:
        """Actions seen since the last reset (T)."""
        return self._n

    def values(self) -> dict[str, float]:
        """Current metric values (as ``episode_metrics`` of everything seen so far)."""
        return _finish(self._n, self._acc)

    def update(self, actions: Any) -> dict[str, float]:
        """Add a chunk of executed actions (K, D) (K may be 0) and return the current values.

        Raises ValueError (state unchanged) on a wrong shape or non-finite values.
        """
        return self.update_valid(_check_actions(actions, self.dim))

    def update_valid(self, new: np.ndarray) -> dict[str, float]:
        """``update`` for a chunk already known to be a finite float64 (K, D) array (the guard's)."""
        k = new.shape[0]
        if k == 0:
            return self.values()
        cfg, acc = self.config, self._acc
        n0 = self._n
        n1 = n0 + k
        m = self._tail.shape[0]                          # remembered rows = min(n0, history)
        kernels = jit.kernels() if self.backend != "numpy" and jit.computes("monitor", FAMILY) else None
        if kernels is not None:
            return self._update_compiled(kernels, new, n0, m)
        ext = np.ascontiguousarray(np.concatenate((self._tail, new))) if m else new
        # A per-step quantity with look-back r exists for steps g >= r and needs rows g−r..g. The new steps
        # that have one are the last cnt(r) = n1 − max(n0, r) steps, all inside ext since m >= min(n0, r).
        w = cfg.momentum_window
        look = max(3, w)
        dd = np.diff(ext[max(0, m - look):], axis=0)     # deltas; the last ones belong to the last steps
        c1 = n1 - max(n0, 1)
        if c1 > 0:
            d = dd[-c1:]
            ad = np.abs(d)
            acc[Acc.tv] += float(ad.sum())
            acc[Acc.vel] += int((ad > self._max_delta).any(axis=1).sum())
            self._update_stall(np.sqrt(np.einsum("ij,ij->i", d, d)) < cfg.stall_threshold)
            sg = np.sign(d) if cfg.reversal_deadband == 0 else np.where(ad > cfg.reversal_deadband, np.sign(d), 0.0)
            self._update_reversal_fraction(sg)
        c2 = n1 - max(n0, 2)
        if c2 > 0:   # paper reversal: sign changes between consecutive deltas, zeros included
            sg2 = np.sign(dd[-(c2 + 1):])
            acc[Acc.rev] += float((sg2[1:] != sg2[:-1]).sum())
        c3 = n1 - max(n0, 3)
        if c3 > 0:   # third differences, iterated exactly as np.diff(a, n=3) does offline
            j3 = np.diff(dd[-(c3 + 2):], n=2, axis=0)
            jm = np.abs(j3).max(axis=1)
            acc[Acc.jerk_sum] += float(jm.sum())
            acc[Acc.jerk_sq] += float(np.dot(jm, jm))
            acc[Acc.jerk_viol] += int(_jerk_exceeds(j3, jm, cfg.jerk_limit).sum())
        cw = n1 - max(n0, w)
        if cw > 0:   # momentum coherence
            e = ext.shape[0]
            mom = (ext[e - cw - 1:e - 1] - ext[e - cw - w:e - w]) / (w - 1)
            cur = dd[-cw:]
            nm = np.sqrt(np.einsum("ij,ij->i", mom, mom))
            nc = np.sqrt(np.einsum("ij,ij->i", cur, cur))
            small = (nm < _COHERENCE_EPS) | (nc < _COHERENCE_EPS)
            cos = np.where(small, 1.0, np.einsum("ij,ij->i", mom, cur) / np.where(small, 1.0, nm * nc))
            acc[Acc.coh_min] = min(acc[Acc.coh_min], float(cos.min()))
            acc[Acc.coh_n] += int(cos.size)
        sw = cfg.spectral_window
        cs = n1 - max(n0, sw - 1)
        if cs > 0:   # spectral: all new windows through one batched kernel call
            ser, hf = self._spectral(ext[ext.shape[0] - cs - sw + 1:])
            acc[Acc.ser_sum] += float(ser.sum())
            acc[Acc.hf_sum] += float(hf.sum())
            acc[Acc.ser_n] += int(ser.size)
        self._n = n1
        self._spectral_state[1] = 0  # the compiled path's sliding DFT does not describe this stream any more
        keep = cfg.history
        self._tail = ext[-keep:].copy() if ext.shape[0] > keep else ext.copy()
        return self.values()

    def _update_compiled(self, kernels: Any, new: np.ndarray, n0: int, m: int) -> dict[str, float]:
        """``update`` through ``action_stream_numba.monitors_kernel`` (same state, same definitions; its
        sliding-DFT state is extra, and any numpy update or reset invalidates it)."""
        ext = np.concatenate((self._tail, new)) if m else np.array(new, dtype=np.float64, order="C")
        if self._compiled_args is None:
            cfg, d = self.config, self.dim
            per_joint = isinstance(cfg.jerk_limit, tuple)
            tables = kernels.spectral_tables(cfg.spectral_window, cfg.spectral_cutoff_bin)
            dp = (d + 7) // 8 * 8
            self._compiled_args = (
                np.array([cfg.stall_threshold, cfg.reversal_deadband, 0.0 if per_joint else cfg.jerk_limit]),
                np.array([cfg.stall_window, cfg.momentum_window, cfg.spectral_window, int(per_joint)], dtype=np.int64),
                np.array(np.broadcast_to(self._max_delta, (d,)), dtype=np.float64),
                np.array(cfg.jerk_limit if per_joint else np.zeros(d), dtype=np.float64), *tables,
                np.zeros((2, tables[1].shape[0], dp)), np.zeros((2, dp)))
        st = self._run_buf
        st[0] = self._run
        a = self._compiled_args
        kernels.monitors_kernel(ext, m, n0, a[0], a[1], a[2], a[3], self._acc_record, st, self._last_sign, a[4], a[5],
                                a[6], a[7], a[8], a[9], a[10], self._spectral_state)
        self._run = int(st[0])
        self._n = n0 + new.shape[0]
        keep = self.config.history
        self._tail = ext[-keep:] if ext.shape[0] > keep else ext  # a view: ext is fresh, never written to
        return self.values()

    def _update_stall(self, still: np.ndarray) -> None:
        """Advance the stall run counter over the new steps' (n,) "did not move" flags, vectorised."""
        wn = self.config.stall_window
        if not still.any():
            self._run = 0
            return
        n = still.size
        if still.all():
            # r = r0 + 1 .. r0 + n; stalled where r >= W.
            r0 = self._run
            self._acc[Acc.stall] += max(0, n - max(0, wn - r0 - 1))
            self._run = r0 + n
            return
        idx = np.arange(n)
        # r_i = i − (last moving index <= i), or carried r0 + i + 1 when no step has moved yet in the chunk.
        last_move = np.maximum.accumulate(np.where(still, -1, idx))
        run = np.where(last_move >= 0, idx - last_move, self._run + idx + 1)
        self._acc[Acc.stall] += int((run >= wn).sum())
        self._run = int(run[-1])

    def _update_reversal_fraction(self, s: np.ndarray) -> None:
        """Count reversals vs the previous non-zero sign per joint; s: (n, D) signs with zeros = no motion."""
        acc = self._acc
        if s.all():
            # Common case (continuous actions): the previous non-zero sign is simply the previous row.
            prev = np.vstack((self._last_sign, s[:-1]))
            opp = prev != 0
            acc[Acc.revf] += int((opp & (s != prev)).sum())
            acc[Acc.revf_n] += int(opp.sum())
            self._last_sign = s[-1].copy()
            return
        stack = np.vstack((self._last_sign, s))                                  # (n + 1, D)
        rows = np.arange(stack.shape[0])[:, None]
        fill = np.maximum.accumulate(np.where(stack != 0, rows, 0), axis=0)      # forward-fill non-zeros
        filled = np.take_along_axis(stack, fill, axis=0)
        prev = filled[:-1]
        opp = (s != 0) & (prev != 0)
        acc[Acc.revf] += int((opp & (s != prev)).sum())
        acc[Acc.revf_n] += int(opp.sum())
        self._last_sign = filled[-1].copy()


@register
class ActionStream(MonitorFamily):
    """The founding paper's metrics and the corrected ones (``ALL_METRICS``) of the executed action stream:
    ``StreamingMonitors`` as a family. It runs the compiled kernel (``action_stream_numba.monitors_kernel``)
    once the kernels are loaded and declare it (``jit.computes("monitor", "action_stream")``), else numpy.
    Executed steps only: its values do not depend on how the steps were chunked (``needs`` is empty)."""

    name = FAMILY
    metrics = ALL_METRICS

    def __init__(self, config: MonitorConfig, dim: int, *, backend: str = "auto",
                 params: Mapping[str, Any] | None = None) -> None:
        self._stream = StreamingMonitors(config, dim, backend=backend)
        super().__init__(config, dim, backend=backend, params=params)

    def reset(self) -> None:
        self._stream.reset()
        self._values = self._stream.values()

    def update(self, view: ChunkView) -> None:
        self._values = self._stream.update_valid(view.executed)

    def values(self) -> dict[str, float]:
        return self._values

    @classmethod
    def episode(cls, chunks: Sequence[ChunkView], config: MonitorConfig, dim: int, *,
                backend: str = "numpy", params: Mapping[str, Any] | None = None) -> dict[str, float]:
        """``episode_metrics`` (the literal reference) of the concatenated executed steps."""
        executed = [v.executed for v in chunks]
        return episode_metrics(np.concatenate(executed) if executed else np.empty((0, dim)), config)
