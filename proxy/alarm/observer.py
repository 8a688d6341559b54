"""The guard's observe step through the compiled kernel (``alarm.numba_kernels.observe_kernel``).

``CompiledObserver`` packs the parameters of the guard's conformal scorer, soft tier and alarm
statistics into the kernel's arrays once, and per chunk moves the statistics' state (kept on the
numpy objects: ``EpisodeAlarm``, the two integer CUSUMs, the guard's tail) in and out, so the
numpy path and the compiled one can alternate between chunks. It gives what the numpy path gives:
the position p-values, ``SoftTier.exceedances`` and ``GuardDetectors.update``'s alarm.

The packed arrays are the same for every guard of one contract and the kernel only reads them, so
guards share one copy (``shared_tables``): a proxy's sessions then keep one contract's calibration
tables (~0.2 MB for 16,000 calibration frames) in the CPU caches instead of evicting each other's.
"""

from __future__ import annotations

import hashlib
import threading
import weakref
from typing import Any

import numpy as np

from safecontract.proxy import jit
from safecontract.proxy.alarm.detectors import GuardDetectors
from safecontract.proxy.contract.conformal import ConformalScorer

__all__ = ["CompiledObserver", "ObserverTables", "compiled_observer", "shared_tables"]

_SOFT_KINDS = ("bounds", "velocity", "acceleration")
_KIND_BIT = {"episode_cusum": 1, "bernoulli_llr_cusum": 2, "paper_cusum": 4}


def _p_table(scorer: ConformalScorer) -> np.ndarray:
    """p-value at every searchsorted rank i = 0..len(scores): ``ConformalScorer.p_values_from_scores``' formula."""
    i = np.arange(scorer.cal_scores.size + 1)
    below = np.where(i > 0, scorer.ranks[np.maximum(i - 1, 0)], 0)
    return (1.0 + (scorer.n_cal - below)) / (scorer.n_cal + 1.0)


def compiled_observer(guard: Any) -> CompiledObserver | None:
    """The guard's compiled observe step once the kernels are loaded (None: the numpy path, for now or
    for good), built on first use and kept in ``guard._observer`` (False = never)."""
    if guard._observer is None and guard.backend != "numpy" and guard.contract is not None:
        kernels = jit.kernels()
        if kernels is None:
            return None
        ep = guard._detectors.episode
        # One position scorer feeds both the p-values and the alarm's evidence in the kernel.
        same_scorer = ep is None or ep.model.position is guard.scorer
        guard._observer = (CompiledObserver(kernels, guard.scorer, guard._soft, guard._detectors, guard.dim)
                           if same_scorer else False)
    return guard._observer or None


class ObserverTables:
    """The read-only kernel arguments of one contract (see ``alarm.numba_kernels`` for the layout): ``vecs``
    (12, D) float64, ``pf`` float64, ``pi`` int64, ``cal`` float64, ``tab`` float64, ``buckets`` int64."""

    __slots__ = ("__weakref__", "buckets", "cal", "pf", "pi", "tab", "vecs")

    def __init__(self, vecs: np.ndarray, pf: np.ndarray, pi: np.ndarray, cal: np.ndarray, tab: np.ndarray,
                 buckets: np.ndarray) -> None:
        self.vecs, self.pf, self.pi, self.cal, self.tab, self.buckets = vecs, pf, pi, cal, tab, buckets

    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.vecs, self.pf, self.pi, self.cal, self.tab, self.buckets

    def same_as(self, other: ObserverTables) -> bool:
        """Bit for bit the same arrays (dtype, shape and bytes)."""
        return all(a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
                   for a, b in zip(self.arrays(), other.arrays(), strict=True))


# Held while some guard uses them: a contract replaced by a new version frees its tables.
_TABLES: weakref.WeakValueDictionary[bytes, ObserverTables] = weakref.WeakValueDictionary()
_TABLES_LOCK = threading.Lock()


def shared_tables(tables: ObserverTables) -> ObserverTables:
    """``tables``, or the equal tables another live guard already uses (compared bit for bit)."""
    h = hashlib.blake2b(digest_size=20)
    for a in tables.arrays():
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    key = h.digest()
    with _TABLES_LOCK:
        held = _TABLES.get(key)
        if held is not None and held.same_as(tables):
            return held
        if held is None:
            _TABLES[key] = tables
        return tables


def _buckets(cal: np.ndarray) -> tuple[int, float, np.ndarray]:
    """(count B, step, table) with table[b] = #{cal < b·step} for b = 0..B (``alarm.numba_kernels._rank``)."""
    n_b = max(16, cal.size // 4)  # ~4 scores per bucket: a short search, and a table that stays in cache
    step = float(cal[-1]) / n_b if cal[-1] > 0 else 1.0
    edges = np.arange(n_b + 1, dtype=np.float64) * step
    return n_b, step, np.searchsorted(cal, edges, side="left").astype(np.int64)


class CompiledObserver:
    """One guard's compiled observe step: its contract's read-only ``tables`` (shared with the other
    guards of that contract) and this guard's own scratch arrays."""

    def __init__(self, kernels: Any, scorer: ConformalScorer | None, soft: Any, detectors: GuardDetectors,
                 dim: int) -> None:
        self._kernel = kernels.observe_kernel
        self.detectors = detectors
        ep = detectors.episode
        model = ep.model if ep is not None else None
        inf = np.full(dim, np.inf)
        ones = np.ones(dim)
        hard = model.hard if model is not None else None
        rows = [scorer.mu if scorer is not None else np.zeros(dim), scorer.sigma if scorer is not None else ones,
                model.velocity.sigma if model is not None else ones,
                model.acceleration.sigma if model is not None else ones]
        rows += [inf * -1, inf, inf, inf] if hard is None else [
            hard.lower, hard.upper, hard.max_delta, inf if hard.max_accel is None else hard.max_accel]
        rows += [inf * -1, inf, inf, inf] if soft is None else [
            soft.lower, soft.upper, soft.max_delta, inf if soft.max_accel is None else soft.max_accel]
        self.vecs = np.ascontiguousarray(np.vstack(rows), dtype=np.float64)
        w = model.weights if model is not None else {}
        thr = ep.threshold if ep is not None else None
        self.pf = np.array([model.stall_threshold if model else 0.0, model.drift if model else 0.0,
                            model.hard_evidence if model else 0.0, np.inf if thr is None else thr,
                            detectors.config.alpha, *(float(w.get(f, 0.0)) for f in
                                                      ("position", "velocity", "acceleration", "stall"))])
        llr, paper = detectors.llr.lattice, detectors.paper.lattice
        pi = [int(scorer is not None), int(hard is not None), int(ep is not None), int(soft is not None),
              llr["up"], llr["down"], llr["alarm_units"], paper["up"], paper["down"], paper["alarm_units"]]
        cal, tab, buckets, bucket_pf, bucket_pi = [], [], [], [], []
        off = t_off = b_off = 0
        scorers = (scorer, *((model.velocity, model.acceleration, model.stall) if model is not None else (None,) * 3))
        for f, sc in enumerate(scorers):
            if sc is None:
                pi += [off, 0, 0, t_off]
                tab.append(np.zeros(1))
                t_off += 1
                bucket_pi += [b_off, 0]
                bucket_pf += [1.0, 1.0]
                continue
            b_count, step, b_table = _buckets(sc.cal_scores)
            bucket_pi += [b_off, b_count]
            bucket_pf += [step, 1.0 / step]
            buckets.append(b_table)
            b_off += b_table.size
            p = _p_table(sc)
            table = np.concatenate((p, -np.log(p))) if f == 0 else -np.log(p)
            pi += [off, sc.cal_scores.size, sc.n_cal, t_off]
            cal.append(sc.cal_scores)
            tab.append(table)
            off += sc.cal_scores.size
            t_off += table.size
        self.tables = shared_tables(ObserverTables(
            self.vecs, np.concatenate((self.pf, bucket_pf)), np.array(pi + bucket_pi, dtype=np.int64),
            np.ascontiguousarray(np.concatenate(cal) if cal else np.zeros(1), dtype=np.float64),
            np.ascontiguousarray(np.concatenate(tab), dtype=np.float64),
            np.concatenate(buckets) if buckets else np.zeros(1, dtype=np.int64)))
        self.vecs, self.pf, self.pi, self.cal, self.tab, self.buckets = self.tables.arrays()
        self.has_scorer = scorer is not None
        self.has_soft = soft is not None
        self._bit = _KIND_BIT.get(detectors.kind, 0)   # (the policy alarm is not the kernel's: the guard adds it)
        self._sf = np.zeros(2)
        self._si = np.zeros(9, dtype=np.int64)
        self._steps = np.empty((3, 64), dtype=np.int64)
        self._soft = np.zeros(3, dtype=np.int64)

    def update(self, tail: np.ndarray, raw_exec: np.ndarray
               ) -> tuple[np.ndarray | None, dict[str, int], bool, np.ndarray]:
        """(p-values or None, soft exceedances, alarm of the selected statistic, new tail (<= 2, D)).

        ``raw_exec``: (K >= 1, D) finite float64 (validated by the guard); ``tail``: the <= 2 raw
        executed steps before it.
        """
        m = tail.shape[0]
        ext = np.concatenate((tail, raw_exec)) if m else np.array(raw_exec, dtype=np.float64, order="C")
        k = raw_exec.shape[0]
        det = self.detectors
        ep, llr, paper = det.episode, det.llr, det.paper
        sf, si = self._sf, self._si
        # The statistics' state lives on the numpy objects (so both paths can alternate): moved in here,
        # and back out below. Every chunk, so as few numpy scalar writes as possible.
        if ep is not None:
            ep_alarms = ep.n_alarms
            sf[0], sf[1] = ep._s, ep.maximum
            si[0], si[1], si[2] = ep._run, ep_alarms, ep.n_steps
        llr_alarms, paper_alarms = llr.n_alarms, paper.n_alarms
        si[3], si[4], si[5], si[6], si[7], si[8] = (llr._s, llr_alarms, llr.n_steps, paper._s, paper_alarms,
                                                    paper.n_steps)
        out_p = np.empty(k)
        steps = self._steps
        if steps.shape[1] < k:
            steps = self._steps = np.empty((3, k), dtype=np.int64)
        soft = self._soft
        fired = self._kernel(ext, m, self.vecs, self.pf, self.pi, self.cal, self.tab, self.buckets, sf, si, out_p,
                             steps, soft)
        after = si.tolist()
        new_tail = ext[-2:] if ext.shape[0] > 2 else ext  # a view of a fresh array no one writes to
        det.changed()
        if ep is not None:
            ep._s, ep.maximum = float(sf[0]), float(sf[1])
            ep._run, ep.n_alarms, ep.n_steps = after[0], after[1], after[2]
            ep._tail = new_tail  # never written to in place (update concatenates)
            if after[1] > ep_alarms:
                ep.alarm_steps.extend(steps[0, :after[1] - ep_alarms].tolist())
        if self.has_scorer:
            llr._s, llr.n_alarms, llr.n_steps = after[3], after[4], after[5]
            paper._s, paper.n_alarms, paper.n_steps = after[6], after[7], after[8]
            if after[4] > llr_alarms:
                llr.alarm_steps.extend(steps[1, :after[4] - llr_alarms].tolist())
            if after[7] > paper_alarms:
                paper.alarm_steps.extend(steps[2, :after[7] - paper_alarms].tolist())
        counts: dict[str, int] = {}
        if self.has_soft:
            b, v, a = soft.tolist()
            if b or v or a:
                counts = {kind: n for kind, n in zip(_SOFT_KINDS, (b, v, a), strict=True) if n}
        return (out_p if self.has_scorer else None), counts, bool(fired & self._bit), new_tail
