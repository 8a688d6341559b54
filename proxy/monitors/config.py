"""Thresholds of the health monitors (``MonitorConfig``): one frozen, JSON-serialisable dataclass.

Split from ``monitors.py`` (which computes the metrics) so that a config can be read, validated
and stored (``contract.metadata["monitors"]``) without the metric kernels.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

__all__ = ["MAX_WINDOW", "MonitorConfig"]

MAX_WINDOW = 1024

# ALOHA transfer-cube per-joint p99 velocity limits of the paper's conformal contract (algorithms.md §2.3), rad/step.
_ALOHA_MAX_DELTA = (0.0015, 0.0169, 0.0123, 0.0092, 0.0169, 0.0138, 0.0734,
                    0.0138, 0.0245, 0.0123, 0.0337, 0.0337, 0.0660, 0.0807)


def _as_limit(value: Any, name: str) -> float | tuple[float, ...]:
    """Normalise a scalar or (D,) limit to a float or a tuple of floats (hashable, frozen-safe)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        v = float(arr)
        if math.isnan(v) or v < 0:
            raise ValueError(f"{name} must be >= 0 (inf = no limit), got {v}")
        return v
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a scalar or a non-empty 1-D array, got shape {arr.shape}")
    if np.isnan(arr).any() or (arr < 0).any():
        raise ValueError(f"{name} entries must be >= 0 (inf = no limit), got {arr.tolist()}")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class MonitorConfig:
    """Thresholds of the health metrics (env units; one step = one executed action).

    stall_threshold      τ: a step "moves" iff ‖Δa_t‖₂ ≥ τ (units/step).
    stall_window         W: a step is stalled once W consecutive steps did not move.
    jerk_limit           limit on |Δ³a| per step: scalar → the paper's test J_t > limit (J_t = L∞ over joints);
                         (D,) → any joint over its own limit. inf = none.
    max_delta            velocity limit per step for ``velocity_violations``: scalar or (D,); inf = none.
    spectral_window      FFT window length (steps) for both spectral metrics, in [4, 1024].
    spectral_cutoff      fraction of the one-sided bins counted as "low" (paper 0.25 → bins 0..3 for W = 32).
    momentum_window      w in [2, 1024]: momentum = mean of the w−1 deltas before the current one.
    reversal_deadband    |Δ| ≤ deadband counts as "no motion" for ``reversal_fraction`` (paper metric: exact 0).

    Defaults are the library defaults of the paper's code (τ = 1, jerk 100, no velocity limit); use
    ``for_task("pusht" | "aloha")`` for the values of the paper's runs, or ``for_contract`` / ``from_max_delta``.
    """

    stall_threshold: float = 1.0
    stall_window: int = 10
    jerk_limit: float | tuple[float, ...] = 100.0
    max_delta: float | tuple[float, ...] = math.inf
    spectral_window: int = 32
    spectral_cutoff: float = 0.25
    momentum_window: int = 5
    reversal_deadband: float = 0.0
    name: str = field(default="default", compare=False)

    def __post_init__(self) -> None:
        # Frozen: normalise through object.__setattr__ so arrays become hashable tuples.
        object.__setattr__(self, "max_delta", _as_limit(self.max_delta, "max_delta"))
        object.__setattr__(self, "jerk_limit", _as_limit(self.jerk_limit, "jerk_limit"))
        if not (math.isfinite(self.stall_threshold) and self.stall_threshold >= 0):
            raise ValueError(f"stall_threshold must be finite and >= 0, got {self.stall_threshold}")
        # Upper bounds keep a config from a request or a stored contract from allocating absurd buffers.
        for nm, lo, hi in (("stall_window", 1, 10**9), ("spectral_window", 4, MAX_WINDOW),
                           ("momentum_window", 2, MAX_WINDOW)):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise ValueError(f"{nm} must be an integer in [{lo}, {hi}], got {v!r}")
            object.__setattr__(self, nm, int(v))
        if not (0.0 < self.spectral_cutoff < 1.0):
            raise ValueError(f"spectral_cutoff must be in (0, 1), got {self.spectral_cutoff}")
        if not (math.isfinite(self.reversal_deadband) and self.reversal_deadband >= 0):
            raise ValueError(f"reversal_deadband must be finite and >= 0, got {self.reversal_deadband}")

    @property
    def spectral_cutoff_bin(self) -> int:
        """Number of low bins c (bins 0..c−1 are "low"): max(1, int(n_bins · cutoff)), n_bins = W//2 + 1."""
        return max(1, int((self.spectral_window // 2 + 1) * self.spectral_cutoff))

    @property
    def history(self) -> int:
        """Actions a streaming monitor must remember: the longest look-back of any metric (the sliding
        DFT of the compiled spectral monitors needs the row leaving the window too: W, not W - 1)."""
        return max(3, self.momentum_window, self.spectral_window)

    def check_dim(self, dim: int) -> None:
        """Raise ValueError if a (D,) limit does not match the action dimension ``dim``."""
        for nm in ("max_delta", "jerk_limit"):
            v = getattr(self, nm)
            if isinstance(v, tuple) and len(v) != dim:
                raise ValueError(f"{nm} has {len(v)} entries but actions have {dim} joints")

    @classmethod
    def for_task(cls, task: str, **overrides: Any) -> MonitorConfig:
        """Thresholds of the paper's monitor runs (algorithms.md §6.3–6.4).

        ``"pusht"``: τ = 2 px, jerk 50 px/step³, velocity 30 px/step. ``"aloha"`` (any ``aloha*`` name): τ = 0.01,
        jerk 0.5, per-joint p99 velocity limits of the paper's transfer-cube contract (14 joints).
        """
        t = task.lower()
        if t == "pusht":
            base = dict(stall_threshold=2.0, jerk_limit=50.0, max_delta=30.0, name="pusht")
        elif t.startswith("aloha"):
            base = dict(stall_threshold=0.01, jerk_limit=0.5, max_delta=_ALOHA_MAX_DELTA, name="aloha")
        else:
            raise ValueError(f"unknown task {task!r}: expected 'pusht' or 'aloha'")
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_max_delta(cls, max_delta: Any, **overrides: Any) -> MonitorConfig:
        """Config whose velocity limit is a contract's (D,) ``max_delta`` (units/step); other fields as given."""
        return cls(max_delta=max_delta, **overrides)

    @classmethod
    def for_contract(cls, contract: Any, **overrides: Any) -> MonitorConfig:
        """Config from any object with a (D,) ``max_delta`` and optional (D,) ``max_jerk`` (e.g. a Contract).

        Duck-typed so this module imports nothing from contract.py. ``overrides`` win over the contract.
        A two-tier contract counts velocity violations against its SOFT limit (``soft_limits``): the
        hard one is what demonstrations never reach, so counting against it would show nothing.
        """
        limits = getattr(contract, "soft_limits", contract)
        kw: dict[str, Any] = {"max_delta": np.asarray(limits.max_delta, dtype=np.float64),
                              "name": str(getattr(contract, "name", "contract"))}
        max_jerk = getattr(contract, "max_jerk", None)
        if max_jerk is not None:
            kw["jerk_limit"] = np.asarray(max_jerk, dtype=np.float64)
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MonitorConfig:
        """Build from a JSON object: optional ``task`` ("pusht"/"aloha") plus any field; unknown keys are errors."""
        if not isinstance(d, Mapping):
            raise ValueError(f"config must be an object, got {type(d).__name__}")
        allowed = {"task", "stall_threshold", "stall_window", "jerk_limit", "max_delta", "spectral_window",
                   "spectral_cutoff", "momentum_window", "reversal_deadband"}
        unknown = set(d) - allowed
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}; allowed: {sorted(allowed)}")
        kw = {k: v for k, v in d.items() if k != "task"}
        for k in ("max_delta", "jerk_limit"):   # JSON has no inf: null means "no limit" (as to_dict writes it)
            if k in kw:
                v = kw[k]
                kw[k] = (math.inf if v is None else
                         [math.inf if x is None else x for x in v] if isinstance(v, list) else v)
        for k in ("stall_threshold", "spectral_cutoff", "reversal_deadband"):
            if k in kw and (isinstance(kw[k], bool) or not isinstance(kw[k], (int, float))):
                raise ValueError(f"config.{k} must be a number, got {kw[k]!r}")
        try:
            if "task" in d:
                if not isinstance(d["task"], str):
                    raise ValueError(f"config.task must be a string, got {d['task']!r}")
                return cls.for_task(d["task"], **kw)
            return cls(**kw)
        except TypeError as e:  # e.g. a list where a number belongs
            raise ValueError(f"invalid config: {e}") from None

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (inf limits become None)."""
        def f(x: float) -> float | None:
            return None if math.isinf(x) else x

        def lim(v: float | tuple[float, ...]) -> Any:
            return [f(x) for x in v] if isinstance(v, tuple) else f(v)
        return {"stall_threshold": self.stall_threshold, "stall_window": self.stall_window,
                "jerk_limit": lim(self.jerk_limit), "max_delta": lim(self.max_delta),
                "spectral_window": self.spectral_window, "spectral_cutoff": self.spectral_cutoff,
                "momentum_window": self.momentum_window, "reversal_deadband": self.reversal_deadband}

    def replace(self, **changes: Any) -> MonitorConfig:
        """A copy with some fields changed."""
        return replace(self, **changes)
