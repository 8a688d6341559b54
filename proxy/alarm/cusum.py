"""Change detection on conformal p-value exceedances, with computed (not assumed) run lengths.

Input stream: x_t = 1[p_t < α] (a conformal p-value exceedance), i.i.d. Bernoulli(p) with p ≤ α in control.

``PaperCUSUM``       the founding paper's detector (algorithms.md §3.1): S = max(0, S + x − k), alarm iff S > h,
                     S ← 0 on alarm. With k = α the in-control drift is zero, so its false-alarm rate is high
                     (ARL₀ ≈ 239 steps for h = 3, α = 0.05, not the claimed exp(h)/k ≈ 402); ``arl`` computes it.
``BernoulliCUSUM``   Page's log-likelihood-ratio CUSUM for p0 → p1: S = max(0, S + LLR(x)), alarm iff S ≥ h,
                     S ← 0 on alarm, with h chosen from a target in-control average run length ARL₀.

Both detectors run on an **integer lattice**: S is kept as an integer multiple of a unit u, and each increment is
an integer number of units. The Markov chain of S on {0, …, H−1} (H = alarm level) is then finite and exact, so
``cusum_arl`` gives the detector's true ARL by solving (I − Q) L = 1 (Brook & Evans 1972), not an
approximation of it. For the paper's CUSUM with k = 1/20 the lattice is exact (u = k); for the LLR CUSUM the
increments log(p1/p0) and log((1−p1)/(1−p0)) are rounded to ``resolution`` units of the down-step, so the detector
is an integer-scaled LLR CUSUM (Reynolds & Stoumbos 1999) whose ARL is exactly what we compute.
Because alarms reset S to 0, alarms form a renewal process: the mean gap between false alarms is ARL₀.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

# Largest lattice (alarm level in units) we solve; beyond this a threshold is unreasonable for Bernoulli input.
_MAX_STATES = 2_000_000


def _check_p(p: float, name: str = "p") -> float:
    p = float(p)
    if not (0.0 <= p <= 1.0) or math.isnan(p):
        raise ValueError(f"{name} must be in [0, 1], got {p}")
    return p


def _transient_matrix(p: float, up: int, down: int, h: int) -> sp.csr_matrix:
    """Q over transient states 0..h−1 of S ← max(0, S + up) w.p. p, max(0, S − down) w.p. 1−p; S ≥ h absorbs."""
    i = np.arange(h)
    j_up = i + up
    j_dn = np.maximum(i - down, 0)
    keep = j_up < h
    rows = np.concatenate((i[keep], i))
    cols = np.concatenate((j_up[keep], j_dn))
    vals = np.concatenate((np.full(int(keep.sum()), p), np.full(h, 1.0 - p)))
    return sp.csr_matrix((vals, (rows, cols)), shape=(h, h))


def cusum_arl(p: float, up: int, down: int, h: int, start: int = 0) -> float:
    """Exact average run length of an integer CUSUM on i.i.d. Bernoulli(p) input.

    Chain: S ← max(0, S + up) when x = 1, S ← max(0, S − down) when x = 0; alarm at the first t with S_t ≥ h.
    Returns E[run length] from S_0 = ``start`` (steps; the alarm step counts), inf when no alarm is reachable.
    up, down, h: integers in lattice units, up ≥ 1, down ≥ 0, h ≥ 1, 0 ≤ start < h.
    """
    p = _check_p(p)
    for nm, v, lo in (("up", up, 1), ("down", down, 0), ("h", h, 1)):
        if int(v) != v or v < lo:
            raise ValueError(f"{nm} must be an integer >= {lo}, got {v}")
    up, down, h = int(up), int(down), int(h)
    if not 0 <= start < h:
        raise ValueError(f"start must be in [0, {h}), got {start}")
    if h > _MAX_STATES:
        raise ValueError(f"alarm level {h} units exceeds {_MAX_STATES} states; use a coarser lattice")
    if p == 0.0:
        return math.inf  # S only moves down: never alarms
    a = sp.identity(h, format="csr") - _transient_matrix(p, up, down, h)
    arl = spla.spsolve(a.tocsc(), np.ones(h))
    return float(arl[start])


def cusum_alarm_probability(p: float, up: int, down: int, h: int, n_steps: int) -> float:
    """P(at least one alarm within the first ``n_steps`` steps) from S_0 = 0, exactly (chain propagation)."""
    p = _check_p(p)
    if n_steps < 0:
        raise ValueError("n_steps must be >= 0")
    q = _transient_matrix(p, int(up), int(down), int(h)).T.tocsr()
    dist = np.zeros(int(h))
    dist[0] = 1.0
    for _ in range(int(n_steps)):
        dist = q @ dist
    return float(max(0.0, 1.0 - dist.sum()))


def _as_exceedances(x: Any) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(x))
    if arr.ndim != 1:
        raise ValueError(f"exceedances must be a bool or a 1-D array, got shape {arr.shape}")
    if arr.dtype.kind == "b":
        return arr
    if arr.dtype.kind in "iuf" and np.isin(arr, (0, 1)).all():
        return arr.astype(bool)
    raise ValueError("exceedances must be booleans (or 0/1)")


class _IntegerCUSUM:
    """Shared integer-lattice CUSUM machinery: S in units, +up on x=1, −down on x=0, alarm at S ≥ H, reset."""

    kind = "cusum"

    def __init__(self, up: int, down: int, alarm_units: int, unit: float) -> None:
        self._up, self._down, self._h, self._unit = int(up), int(down), int(alarm_units), float(unit)
        self.reset()

    def reset(self) -> None:
        """Zero the statistic and the counters (new episode)."""
        self._s = 0
        self.n_alarms = 0
        self.n_steps = 0
        self.alarm_steps: list[int] = []

    @property
    def statistic(self) -> float:
        """Current statistic S in the detector's natural units."""
        return self._s * self._unit

    @property
    def threshold(self) -> float:
        """Alarm level in the same units as ``statistic`` (see the subclass for strict vs non-strict)."""
        raise NotImplementedError

    @property
    def lattice(self) -> dict[str, float]:
        """The integer chain: up / down steps and alarm level (units), and the unit size."""
        return {"up": self._up, "down": self._down, "alarm_units": self._h, "unit": self._unit}

    def update(self, x: Any) -> bool:
        """Feed one exceedance or a 1-D array of them (in time order); True if any alarm fired.

        Alarm steps (0-based global step indices) are appended to ``alarm_steps``; S resets to 0 on alarm.
        """
        xs = _as_exceedances(x)
        s, up, down, h = self._s, self._up, self._down, self._h
        fired = False
        base = self.n_steps
        # A Python loop over ints: the reset-on-alarm recursion is inherently sequential, and chunks are short.
        for i, xi in enumerate(xs.tolist()):
            s = s + up if xi else (s - down if s > down else 0)
            if s >= h:
                s = 0
                fired = True
                self.n_alarms += 1
                self.alarm_steps.append(base + i)
        self._s = s
        self.n_steps += xs.size
        return fired

    def arl(self, p: float) -> float:
        """Exact average run length (steps from S = 0 to an alarm) when exceedances are Bernoulli(p)."""
        return cusum_arl(p, self._up, self._down, self._h)

    def alarm_probability(self, p: float, n_steps: int) -> float:
        """Exact P(≥ 1 alarm within n_steps from S = 0) under Bernoulli(p) exceedances (e.g. one episode)."""
        return cusum_alarm_probability(p, self._up, self._down, self._h, n_steps)

    def summary(self) -> dict[str, Any]:
        """JSON-safe state: kind, statistic, threshold, n_alarms, n_steps."""
        return {"kind": self.kind, "statistic": float(self.statistic), "threshold": float(self.threshold),
                "n_alarms": int(self.n_alarms), "n_steps": int(self.n_steps)}


class PaperCUSUM(_IntegerCUSUM):
    """The paper's CUSUM: S = max(0, S + x − k), alarm iff S > h, reset to 0 on alarm (algorithms.md §3.1).

    k (the paper's ``expected_rate``, default α = 0.05) and h (default 3.0, the paper's SafetyGuard) are made
    rational with denominator ≤ ``max_denominator`` and S is kept exactly on the lattice of 1/q, q = lcm of the
    denominators. Exact arithmetic matters: accumulating 0.05 steps in floating point puts S a rounding error
    above or below h, so whether ``S > h`` fires at S = h would depend on the order of operations.
    Raises ValueError if k or h is not within 1e-12 of such a rational.
    """

    kind = "paper_cusum"

    def __init__(self, k: float = 0.05, h: float = 3.0, *, max_denominator: int = 10_000) -> None:
        if not (0.0 < k < 1.0):
            raise ValueError(f"k must be in (0, 1), got {k}")
        if not (h > 0 and math.isfinite(h)):
            raise ValueError(f"h must be finite and > 0, got {h}")
        fk = Fraction(k).limit_denominator(max_denominator)
        fh = Fraction(h).limit_denominator(max_denominator)
        if abs(float(fk) - k) > 1e-12 or abs(float(fh) - h) > 1e-12:
            raise ValueError(f"k={k}, h={h} are not rationals with denominator <= {max_denominator}")
        q = math.lcm(fk.denominator, fh.denominator)
        self.k, self.h = float(k), float(h)
        # S > h on the lattice of 1/q  ⇔  S·q ≥ h·q + 1.
        super().__init__(up=int((1 - fk) * q), down=int(fk * q), alarm_units=int(fh * q) + 1, unit=1.0 / q)

    @property
    def threshold(self) -> float:
        """h (alarm when the statistic exceeds it strictly)."""
        return self.h


class BernoulliCUSUM(_IntegerCUSUM):
    """Page's LLR CUSUM for a Bernoulli exceedance rate p0 (in control) → p1 > p0 (out of control).

    Increments (nats): x = 1 → log(p1/p0) > 0, x = 0 → log((1−p1)/(1−p0)) < 0. The down-step is ``resolution``
    units (u = |log((1−p1)/(1−p0))| / resolution) and the up-step is the nearest integer number of units, so the
    implemented statistic is the LLR to within u/2 per up-step. Alarm iff S ≥ threshold_units·u; S ← 0 on alarm.
    Construct with ``for_arl`` to get the smallest threshold whose computed ARL₀ reaches a target.
    """

    kind = "bernoulli_cusum"

    def __init__(self, p0: float, p1: float, threshold_units: int, *, resolution: int = 20) -> None:
        p0, p1 = _check_p(p0, "p0"), _check_p(p1, "p1")
        if not (0.0 < p0 < p1 < 1.0):
            raise ValueError(f"need 0 < p0 < p1 < 1, got p0={p0}, p1={p1}")
        if int(resolution) != resolution or resolution < 1:
            raise ValueError(f"resolution must be an integer >= 1, got {resolution}")
        if int(threshold_units) != threshold_units or threshold_units < 1:
            raise ValueError(f"threshold_units must be an integer >= 1, got {threshold_units}")
        self.p0, self.p1, self.resolution = p0, p1, int(resolution)
        up, down, unit = self.lattice_steps(p0, p1, int(resolution))
        self.llr_up, self.llr_down = math.log(p1 / p0), math.log((1 - p1) / (1 - p0))
        super().__init__(up=up, down=down, alarm_units=int(threshold_units), unit=unit)

    @staticmethod
    def lattice_steps(p0: float, p1: float, resolution: int) -> tuple[int, int, float]:
        """(up units, down units, unit in nats) of the integer-scaled LLR."""
        down_nats = -math.log((1 - p1) / (1 - p0))
        unit = down_nats / resolution
        up = max(1, round(math.log(p1 / p0) / unit))
        return int(up), int(resolution), unit

    @property
    def threshold(self) -> float:
        """Alarm level h in nats (alarm when the statistic reaches it)."""
        return self._h * self._unit

    @classmethod
    def for_arl(cls, p0: float, p1: float, target_arl0: float, *, resolution: int = 20) -> BernoulliCUSUM:
        """The detector with the smallest threshold whose computed in-control ARL (at p0) is ≥ target_arl0.

        ARL₀ is non-decreasing in the threshold, so a doubling search then bisection on the integer alarm level
        finds it with O(log H) exact chain solves.
        """
        if not (target_arl0 >= 1 and math.isfinite(target_arl0)):
            raise ValueError(f"target_arl0 must be finite and >= 1, got {target_arl0}")
        p0, p1 = _check_p(p0, "p0"), _check_p(p1, "p1")
        if not (0.0 < p0 < p1 < 1.0):
            raise ValueError(f"need 0 < p0 < p1 < 1, got p0={p0}, p1={p1}")
        up, down, _ = cls.lattice_steps(p0, p1, int(resolution))
        lo, hi = 0, 1   # invariant once found: arl(lo) < target <= arl(hi); arl(0 units) := 1 (alarm at once)
        while cusum_arl(p0, up, down, hi) < target_arl0:
            lo, hi = hi, hi * 2
            if hi > _MAX_STATES:
                raise ValueError(f"target ARL0 {target_arl0} needs more than {_MAX_STATES} lattice states")
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if cusum_arl(p0, up, down, mid) >= target_arl0:
                hi = mid
            else:
                lo = mid
        return cls(p0, p1, hi, resolution=resolution)

    @property
    def arl0(self) -> float:
        """Computed in-control ARL (mean steps between false alarms when the exceedance rate is p0)."""
        return self.arl(self.p0)

    @property
    def arl1(self) -> float:
        """Computed zero-state out-of-control ARL at p1 (mean detection delay when the shift is present at S = 0)."""
        return self.arl(self.p1)

    def summary(self) -> dict[str, Any]:
        """JSON-safe state plus p0, p1."""
        d = super().summary()
        d.update(p0=self.p0, p1=self.p1)
        return d
