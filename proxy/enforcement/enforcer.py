"""Enforcement of a contract's HARD tier over action chunks (the soft tier is never enforced).

The modes are classes registered in ``modes.py`` (adding one: see there); the enforcer asks the mode
what to do with a violating chunk (``changes_actions``, ``holds_on_violation``, ``correct``) and never
compares mode names. The compiled kernel (``numba_kernels.py``) runs only the modes it declares
(``jit.computes("mode", name)``); every other mode runs on the numpy reference here.

An :class:`Enforcer` receives chunks ``(H, D)`` (H steps, D joints, env units) one after another and
carries state between them: the last executed actions (at most three, for velocity/acceleration/jerk
checks across chunk boundaries). With ``executed_steps = K`` the robot executes only the first K steps
of each chunk, so the carried predecessor of the next chunk is the enforced action at index ``K-1``.
Only the contract's hard limits (``lower``, ``upper``, ``max_delta``, ``max_accel``, ``max_jerk``)
are checked here; the per-step arithmetic lives in ``numpy_kernels.py``.

Validity: NaN/±Inf anywhere, a shape other than ``(H, contract.dim)`` with ``H >= 1``, or a dtype that
is not real-numeric (bool, complex, object, str, datetime, ...) is never passed on, in any mode: the
chunk is replaced by a hold and recorded (kind ``non_finite`` / ``shape`` / ``dtype``).

Holds repeat :attr:`Enforcer.last_action`. When there is no predecessor yet (first chunk of a
session, no :meth:`Enforcer.reset` with a robot state) the hold target is ``hold_target`` when the
caller passes one (the robot's measured position, clipped to the hard bounds), else
:class:`NoSafeActionError` is raised before any state changes: an invented pose would be a jump. A
hold is a stop: it always satisfies bounds and velocity, but stopping a moving arm can itself exceed
an acceleration/jerk limit; holds are exempt from those two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from safecontract.proxy import jit
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.enforcement.modes import get_mode
from safecontract.proxy.enforcement.numpy_kernels import (
    KernelBuffers,
    Limits,
    kind_counts,
    pack_limits,
)
from safecontract.proxy.enforcement.violations import KINDS, Violation, ViolationTable, detect_violations, quick_ok

__all__ = ["KINDS", "EnforceResult", "Enforcer", "NoSafeActionError", "Violation"]


class NoSafeActionError(ValueError):
    """A hold is needed but no safe action is known: nothing was executed yet and the robot's current
    position was not given. Commanding an invented pose (a contract midpoint, a rejected action)
    would be a jump, not a stop: the caller must fail the robot's session instead.
    """


@dataclass
class EnforceResult:
    """Outcome of :meth:`Enforcer.enforce` for one chunk.

    ``actions``: (H, D) enforced chunk; dtype = the input's float dtype (float64 for integer input,
    and for the pathological case of a contract with a pinned joint not representable in that dtype).
    ``violations``: of the RAW chunk (all H steps, executed or not) against the hard tier, with the
    carried predecessors for the first steps; sorted by (index, joint, kind); a column table
    (``ViolationTable``, a ``Sequence[Violation]``).
    ``modified``: (H,) bool, step changed by enforcement. ``held``: the chunk was replaced by a hold.
    """

    actions: np.ndarray
    violations: ViolationTable
    modified: np.ndarray
    held: bool
    hold_reason: str | None = None
    #: max |actions - raw| over the chunk when the compiled kernel measured it (None: not measured)
    max_correction: float | None = None
    #: ``count_nonzero(modified)`` when the compiled kernel counted it (None: not counted)
    n_modified: int | None = None


class Enforcer:
    """Stateful hard-tier enforcement over successive (H, D) chunks of one session (not thread-safe:
    one instance per session).

    ``executed_steps`` K: how many leading steps of each chunk the robot executes (None = all). The
    carried state after a chunk is the enforced (or, in monitor mode, raw) action at index K-1 and
    the two before it (for acceleration/jerk across chunk boundaries). ``mode``: a name registered in
    ``modes.py`` (ValueError naming the choices for any other). ``backend``: "auto" | "numpy" | "numba"
    (``safecontract.proxy.jit``): records and the mode's recurrence of float64 / float32 chunks through the
    compiled kernel (bit-identical results) when the kernel computes the mode, the numpy reference otherwise.
    """

    def __init__(self, contract: Contract, mode: str = "clip", executed_steps: int | None = None, *,
                 backend: str = "auto") -> None:
        if not isinstance(contract, Contract):
            raise ValueError(f"Enforcer needs a Contract, got {type(contract).__name__}")
        self._mode = get_mode(mode)  # raises on an unknown name, naming the registered ones
        if executed_steps is not None and (isinstance(executed_steps, bool) or int(executed_steps) != executed_steps
                                           or executed_steps < 1):
            raise ValueError(f"executed_steps must be a positive integer or None, got {executed_steps!r}")
        self.contract = contract
        self.mode = mode
        self.executed_steps = None if executed_steps is None else int(executed_steps)
        self._dim = contract.dim
        self._limits: dict[np.dtype, Limits] = {}
        self._hist = np.empty((0, self._dim))  # last <= 3 executed actions, oldest first, float64
        self._last_horizon: int | None = None
        self._scratch = [np.empty((64, self._dim))]  # carried history + chunk, for the quick test
        self.backend = jit.select(backend)  # see safecontract.proxy.jit; "numba" waits for the kernels here
        # True: the loaded kernels compute this mode; False: numpy for good (numpy backend, or kernels that
        # do not declare the mode); None: not loaded yet (a bool, not the kernels: an Enforcer deep-copies)
        self._compiled: bool | None = False if self.backend == "numpy" else None
        self._mode_code = 0  # the mode's numba_kernels.MODE_CODES entry, once _compiled
        self._packed: dict[np.dtype, tuple[np.ndarray, np.ndarray]] = {}
        self._kbuf: KernelBuffers | None = None
        # enforce_fast's (kernel, packed limits, io) for float64 / float32 chunks, made on its first call
        # with the kernels loaded
        self._fast_packed: tuple[Any, np.ndarray, np.ndarray] | None = None
        self._fast_packed32: tuple[Any, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ state
    @property
    def has_history(self) -> bool:
        """True once an action was executed (or given by ``reset``): holds then repeat the last one."""
        return len(self._hist) > 0

    @property
    def last_action(self) -> np.ndarray | None:
        """(D,) float64 copy of the last executed, enforced action (the hold target), or None."""
        return self._hist[-1].copy() if len(self._hist) else None

    def reset(self, last_action: np.ndarray | None = None) -> None:
        """Forget the carried state (new episode); optionally seed it with the robot's current action.

        A given ``last_action`` must be a finite (D,) vector; it becomes the only history entry
        (velocity is checked against it, acceleration starts after two more steps).
        """
        self._last_horizon = None
        if last_action is None:
            self._hist = np.empty((0, self._dim))
            return
        a = np.asarray(last_action)
        if a.dtype.kind not in "iuf" or a.shape != (self._dim,) or not np.isfinite(a).all():
            raise ValueError(f"reset(last_action) needs a finite real ({self._dim},) vector, got {a.dtype} {a.shape}")
        self._hist = a.astype(np.float64).reshape(1, self._dim)

    def _limits_for(self, dtype: np.dtype) -> Limits:
        lim = self._limits.get(dtype)
        if lim is None:
            lim = self._limits[dtype] = Limits(self.contract, dtype)
        return lim

    # ------------------------------------------------------------------ holds
    def _hold_value(self, lim: Limits, hold_target: np.ndarray | None) -> np.ndarray:
        if len(self._hist):
            target = self._hist[-1]
            if not self._mode.changes_actions:
                return target  # the robot is there already; moving it "into bounds" is not a hold
        elif hold_target is not None:
            target = _check_target(hold_target, self._dim)
        else:
            raise NoSafeActionError(
                "a hold is needed before any action was executed and the robot's current position is unknown "
                "(declare the contract's state_key so the robot's observation provides it)")
        return np.clip(target, lim.lo_l, lim.hi_l)

    def _kernels(self) -> Any:
        """The loaded kernels when they compute this mode (``jit.computes("mode", name)``), else None (the
        numpy reference). Decided once the kernels are loaded: a mode no kernel declares stays on numpy."""
        compiled = self._compiled
        if compiled is None:
            loaded = jit.kernels()
            if loaded is None:
                return None
            compiled = self._compiled = jit.computes("mode", self.mode)
            if compiled:
                self._mode_code = loaded.MODE_CODES[self.mode]
            return loaded if compiled else None
        return jit.kernels() if compiled else None

    def hold_chunk(self, horizon: int, dim: int, dtype: Any, *, hold_target: np.ndarray | None = None) -> np.ndarray:
        """(horizon, dim) chunk repeating the last safe action (see module docstring when none).

        ``dim`` must equal the contract's D; ``dtype`` a real float dtype (others give float64).
        Does not change the carried state (the caller decides whether the hold is executed).
        """
        if dim != self._dim:
            raise ValueError(f"hold_chunk dim {dim} != contract dim {self._dim}")
        if int(horizon) < 1:
            raise ValueError(f"hold_chunk horizon must be >= 1, got {horizon}")
        dt = np.dtype(dtype) if np.dtype(dtype).kind == "f" else np.dtype(np.float64)
        lim = self._limits_for(dt)
        value = self._hold_value(lim, hold_target)
        return np.tile(value.astype(lim.out_dtype), (int(horizon), 1))

    # ------------------------------------------------------------------ main entry
    def enforce(self, chunk: Any, chunk_index: int = 0, step_start: int = 0, *,
                hold_target: np.ndarray | None = None) -> EnforceResult:
        """Check and enforce one chunk; update the carried state; never returns NaN/Inf/a wrong shape.

        ``chunk``: array-like (H, D), real numeric. ``chunk_index``/``step_start`` only label the
        violation records (``step = step_start + index``). ``hold_target``: (D,) robot position used
        if this chunk must be held and nothing was executed yet (clipped to the hard bounds).
        Raises :class:`NoSafeActionError` (state unchanged) when such a hold has no target.
        """
        if type(chunk_index) is not int or type(step_start) is not int:  # (int() of an int still costs a call)
            chunk_index, step_start = int(chunk_index), int(step_start)
        if (type(chunk) is np.ndarray and chunk.dtype == _F64 and chunk.ndim == 2 and chunk.shape[1] == self._dim
                and chunk.shape[0] >= 1 and self._compiled is not False):
            # the common case, in short: a float64 (H, D) array, kernels loaded
            kernels = jit.kernels() if self._compiled else self._kernels()
            if kernels is not None:
                lim = self._limits.get(_F64) or self._limits_for(_F64)
                return self._enforce_compiled(kernels, chunk, chunk, lim, _F64, chunk_index, step_start, hold_target)
        # ---- dtype / shape / finiteness: these are never passed on, in any mode
        try:
            arr = np.asarray(chunk)
        except (ValueError, TypeError) as exc:  # ragged nested lists etc.
            return self._invalid(None, "shape", f"not an array: {exc}", chunk_index, step_start, math.nan, math.nan,
                                 hold_target)
        kind = arr.dtype.kind
        if kind not in "iuf":
            return self._invalid(arr, "dtype", f"dtype {arr.dtype} is not real-numeric", chunk_index, step_start,
                                 math.nan, math.nan, hold_target)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != self._dim:
            bad_ndim = arr.ndim != 2
            value = float(arr.ndim) if bad_ndim else float(arr.shape[1] if arr.shape[0] >= 1 else 0)
            limit = 2.0 if bad_ndim else float(self._dim if arr.shape[0] >= 1 else 1)
            return self._invalid(arr, "shape", f"shape {arr.shape} is not (H>=1, {self._dim})", chunk_index,
                                 step_start, value, limit, hold_target)
        out_dtype = arr.dtype if kind == "f" and arr.dtype.itemsize <= 8 else np.dtype(np.float64)
        lim = self._limits_for(out_dtype)
        raw = arr.astype(np.float64, copy=False)
        hist = self._hist
        kernels = self._kernels()
        if kernels is not None and lim.out_type in (None, np.float32):
            return self._enforce_compiled(kernels, arr, raw, lim, out_dtype, chunk_index, step_start, hold_target)
        if quick_ok(raw, hist, lim, self.contract.max_jerk, self._scratch):  # False for NaN/Inf too
            # Compliant (the common case): a bit-identical copy, no records, no per-step work.
            self._last_horizon = raw.shape[0]
            return self._finish(np.array(arr, dtype=out_dtype, copy=True, order="C"), raw, ViolationTable.empty(),
                                False, None, unchanged=True)
        if not np.isfinite(raw).all():
            return self._non_finite(raw, lim, chunk_index, step_start, hold_target)
        self._last_horizon = raw.shape[0]
        violations = detect_violations(raw, hist, lim, self.contract.max_jerk, chunk_index, step_start)
        if not len(violations):
            # Unchanged values keep the input dtype even when lim.out_dtype fell back to float64.
            return self._finish(np.array(arr, dtype=out_dtype, copy=True, order="C"), raw, violations, False, None,
                                unchanged=True)
        return self._on_violation(arr, raw, hist, lim, violations, out_dtype, hold_target)

    def enforce_fast(self, chunk: np.ndarray, chunk_index: int, step_start: int
                     ) -> tuple[np.ndarray, np.ndarray, ViolationTable, dict[str, int], int, float] | None:
        """`enforce` for the hot case, with no result object: a finite float64 or float32 (H, D)
        ndarray (what policies send), the compiled kernels loaded and computing the mode, a mode that never
        holds a valid chunk.

        Returns (actions (H, D) in the chunk's dtype, the chunk as float64 (H, D), violations, counts
        per kind, steps modified, max |actions - raw|): the same values and state update as `enforce`.
        None, with nothing changed, for anything else (other dtypes, NaN/Inf, a mode that holds on a
        violation or that no kernel computes, kernels not loaded yet, a float32 contract that needs
        float64 output): the caller then calls `enforce`, which handles every case.
        """
        if type(chunk) is not np.ndarray:
            return None
        dtype = chunk.dtype
        if dtype == _F64:
            fast = self._fast_packed
        elif dtype == _F32:
            fast = self._fast_packed32
        else:
            return None
        if fast is None:
            kernels = None if self._mode.holds_on_violation else self._kernels()
            if kernels is None:
                return None
            lim = self._limits_for(dtype)
            if lim.out_type not in (None, np.float32):  # float32 with a joint pinned off its grid: float64 output
                return None
            fast = (kernels.enforce_kernel, *pack_limits(lim, self.contract.max_jerk, self._mode_code))
            if dtype == _F64:
                self._fast_packed = fast
            else:
                self._fast_packed32 = fast
        shape = chunk.shape
        if len(shape) != 2 or shape[1] != self._dim or not shape[0]:
            return None
        raw = chunk
        flags = chunk.flags
        if dtype != _F64 or not (flags.c_contiguous and flags.writeable and flags.aligned):
            # float32, or e.g. a read-only view of a wire frame: the kernel has one signature
            raw = np.array(chunk, dtype=np.float64, order="C")
        buf = self._kbuf
        if buf is None or buf.shape != shape:
            buf = self._kbuf = KernelBuffers(shape)
        out = np.empty(shape)
        kernel, lim_rows, io = fast
        n = kernel(raw, self._hist, lim_rows, step_start, chunk_index, out, buf.rec, buf.modified, io)
        if n < 0:
            return None  # NaN/Inf: the general path holds (and records) it
        h = shape[0]
        self._last_horizon = h
        k = h if self.executed_steps is None else min(self.executed_steps, h)
        # float64 ``out`` holds the actions exactly (float32 corrections were rounded in the kernel)
        self._hist = out[k - 3:k].copy() if k >= 3 else np.concatenate([self._hist, out[:k]])[-3:]
        changes = self._mode.changes_actions
        if n == 0 or not changes:  # unchanged: a bit-identical copy of the chunk
            actions = out if dtype == _F64 else np.array(chunk, order="C")
            if n == 0:
                return actions, raw, _EMPTY_TABLE, {}, 0, 0.0
        else:
            actions = out if dtype == _F64 else out.astype(np.float32)
        _, _, _, _, n_mod, worst, bounds, velocity, acceleration, jerk = io.tolist()
        counts = kind_counts(bounds, velocity, acceleration, jerk)
        viol = ViolationTable.from_block(buf.rec[:n].copy(), counts)
        if not changes:
            return actions, raw, viol, dict(counts), 0, 0.0
        return actions, raw, viol, dict(counts), int(n_mod), worst

    def _enforce_compiled(self, kernels: Any, arr: np.ndarray, raw: np.ndarray, lim: Limits, out_dtype: np.dtype,
                          chunk_index: int, step_start: int, hold_target: np.ndarray | None) -> EnforceResult:
        """The same as the numpy path above, with records and the clip / scale recurrence compiled
        (``numba_kernels.enforce_kernel``, bit-identical to detect_violations and the mode's ``correct``).
        Every chunk, so few Python objects: reused buffers; the records, one (n, 8) block for the table."""
        h = raw.shape[0]
        flags = raw.flags
        if not (flags.c_contiguous and flags.writeable):
            raw = np.array(raw, dtype=np.float64, order="C")  # one signature: C-contiguous, writable
        packed = self._packed.get(lim.out_dtype)
        if packed is None:
            packed = self._packed[lim.out_dtype] = pack_limits(lim, self.contract.max_jerk, self._mode_code)
        buf = self._kbuf
        if buf is None or buf.shape != raw.shape:
            buf = self._kbuf = KernelBuffers(raw.shape)
        out = np.empty_like(raw)
        modified = np.empty(h, dtype=np.bool_)
        lim_rows, io = packed
        n = kernels.enforce_kernel(raw, self._hist, lim_rows, step_start, chunk_index, out, buf.rec, modified, io)
        if n < 0:
            return self._non_finite(raw, lim, chunk_index, step_start, hold_target)
        self._last_horizon = h
        stats = io.tolist()  # io[4:]: the kernel's stats (steps changed, max correction, records per kind)
        viol = _EMPTY_TABLE if n == 0 else ViolationTable.from_block(buf.rec[:n].copy(), kind_counts(*stats[6:]))
        n_mod, worst = stats[4], stats[5]
        mode = self._mode
        if n == 0 or not mode.changes_actions:  # unchanged: out is a bit-identical copy of raw (float64)
            actions = out if arr.dtype == _F64 else np.array(arr, dtype=out_dtype, copy=True, order="C")
            n_mod, worst = 0, 0.0
        elif mode.holds_on_violation:
            return self._on_violation(arr, raw, self._hist, lim, viol, out_dtype, hold_target)
        else:
            actions = out if lim.out_type is None else out.astype(lim.out_dtype)
        # _finish's state update, inlined: float64 ``out`` holds ``actions`` exactly (float32 ones are rounded)
        k = h if self.executed_steps is None else min(self.executed_steps, h)
        self._hist = out[k - 3:k].copy() if k >= 3 else np.concatenate([self._hist, out[:k]])[-3:]
        return EnforceResult(actions, viol, modified, False, None, worst, int(n_mod))

    # ------------------------------------------------------------------ internals
    def _on_violation(self, arr: np.ndarray, raw: np.ndarray, hist: np.ndarray, lim: Limits,
                      violations: ViolationTable, out_dtype: np.dtype, hold_target: np.ndarray | None
                      ) -> EnforceResult:
        """What the mode does with a finite (H, D) chunk with at least one hard violation (the numpy
        reference). ``arr``: the chunk as given (its dtype decides the output dtype); ``raw``: (H, D)
        float64 of it; ``hist``: the carried executed actions; ``violations``: of ``raw``, sorted."""
        mode = self._mode
        if not mode.changes_actions:  # record only: the chunk passes bit-identical
            out = np.array(arr, dtype=out_dtype, copy=True, order="C")
            return self._finish(out, raw, violations, False, None, unchanged=True)
        if mode.holds_on_violation:
            kinds = [KINDS[k] for k in sorted(set(violations.kind.tolist()))]
            return self._hold(raw.shape[0], lim, raw, violations, f"{mode.name}: {', '.join(kinds)} violation",
                              hold_target)
        enforced = mode.correct(raw, hist, lim)
        out = enforced.astype(lim.out_dtype, copy=False)
        if out is enforced or out is raw:  # the state and the caller's chunk never alias the output
            out = out.copy()
        return self._finish(out, raw, violations, False, None)

    def _finish(self, out: np.ndarray, raw: np.ndarray | None, violations: ViolationTable, held: bool,
                reason: str | None, unchanged: bool = False) -> EnforceResult:
        H = len(out)
        if unchanged:
            modified = np.zeros(H, dtype=bool)
        elif raw is not None and raw.shape == out.shape:
            modified = (out != raw).any(axis=1)
        else:
            modified = np.ones(H, dtype=bool)
        k = H if self.executed_steps is None else min(self.executed_steps, H)
        if k >= 3:
            self._hist = out[k - 3:k].astype(np.float64)  # astype copies: the state never aliases output
        else:
            self._hist = np.concatenate([self._hist, out[:k].astype(np.float64)])[-3:]
        return EnforceResult(out, violations, modified, held, reason)

    def _hold(self, horizon: int, lim: Limits, raw: np.ndarray | None, violations: ViolationTable,
              reason: str, hold_target: np.ndarray | None) -> EnforceResult:
        value = self._hold_value(lim, hold_target)  # may raise NoSafeActionError: state untouched
        out = np.tile(value.astype(lim.out_dtype), (horizon, 1))
        return self._finish(out, raw, violations, True, reason)

    def _invalid(self, arr: np.ndarray | None, kind: str, reason: str, chunk_index: int, step_start: int,
                 value: float, limit: float, hold_target: np.ndarray | None) -> EnforceResult:
        if arr is not None and arr.ndim == 2 and arr.shape[0] >= 1:
            horizon = arr.shape[0]
        else:
            horizon = self._last_horizon or 1
        magnitude = abs(value - limit) if kind == "shape" and math.isfinite(value) else math.inf
        viol = ViolationTable.from_records(
            [Violation(int(step_start), int(chunk_index), 0, -1, kind, value, limit, magnitude)])
        dt = arr.dtype if arr is not None and arr.dtype.kind == "f" and arr.dtype.itemsize <= 8 else np.float64
        lim = self._limits_for(np.dtype(dt))
        return self._hold(horizon, lim, None, viol, f"{kind}: {reason}", hold_target)

    def _non_finite(self, raw: np.ndarray, lim: Limits, chunk_index: int, step_start: int,
                    hold_target: np.ndarray | None) -> EnforceResult:
        t_idx, j_idx = np.nonzero(~np.isfinite(raw))
        n = t_idx.size
        viol = ViolationTable.of(step_start, chunk_index, t_idx, j_idx, np.full(n, KINDS.index("non_finite")),
                                 raw[t_idx, j_idx], np.full(n, math.nan), np.full(n, math.inf))
        result = self._hold(raw.shape[0], lim, raw, viol, f"non_finite: {len(viol)} NaN/Inf values", hold_target)
        self._last_horizon = raw.shape[0]
        return result


_EMPTY_TABLE, _F64, _F32 = ViolationTable.empty(), np.dtype(np.float64), np.dtype(np.float32)


def _check_target(target: Any, dim: int) -> np.ndarray:
    a = np.asarray(target)
    if a.dtype.kind not in "iuf" or a.shape != (dim,) or not np.isfinite(a).all():
        raise ValueError(f"hold_target must be a finite real ({dim},) vector, got {a.dtype} {a.shape}")
    return a.astype(np.float64)
