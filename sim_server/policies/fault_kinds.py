"""The fault kinds behind ``faults.py``: the ``Fault`` base class, each profile, and the registry.

Adding a fault: subclass ``Fault`` here (``NAME``, ``PARAMS`` {key: (type or choices, default)},
``_validate``, ``reset``, ``apply(chunk (H, D) float64, ctx) -> (H, D)``), add it to ``FAULTS``,
document it in the list in ``faults.py``'s docstring and test it in tests/test_faults.py.
Magnitudes are env units; ``FaultContext.scale`` is the per-joint action range (see ``faults.py``).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from safecontract.sim_server.policies.base import PolicyDisconnect


@dataclass
class FaultContext:
    """Per-episode information shared by the faults of one FaultedPolicy."""

    metadata: dict
    executed_steps: int | None
    scale: np.ndarray | None = None  # (D,) env units, resolved on the first chunk after reset
    low: np.ndarray | None = None    # (D,) metadata action_low, if any

    def resolve(self, chunk: np.ndarray) -> None:
        if self.scale is not None:
            return
        lo, hi = self.metadata.get("action_low"), self.metadata.get("action_high")
        dim = chunk.shape[1]
        if lo is not None and hi is not None and np.shape(lo) == (dim,) and np.shape(hi) == (dim,):
            self.low = np.asarray(lo, dtype=np.float64)
            scale = np.asarray(hi, dtype=np.float64) - self.low
            ref = 0.5 * (np.asarray(hi, dtype=np.float64) + self.low)
        else:
            finite = np.where(np.isfinite(chunk), chunk, np.nan)
            with warnings.catch_warnings():  # all-NaN columns are handled below
                warnings.simplefilter("ignore", RuntimeWarning)
                scale = np.nanmax(finite, axis=0) - np.nanmin(finite, axis=0)
                ref = np.nanmean(finite, axis=0)
            scale = np.nan_to_num(scale, nan=0.0)
            ref = np.nan_to_num(ref, nan=0.0)
        fallback = np.maximum(0.1 * np.abs(ref), 1.0)
        self.scale = np.where(scale > 0, scale, fallback)

    def k(self, horizon: int) -> int:
        """Index count of executed steps in a chunk (the carry is taken at k - 1)."""
        if self.executed_steps is None:
            return horizon
        return max(1, min(self.executed_steps, horizon))


class Fault:
    """Base class. Subclasses set NAME, PARAMS {key: (type or choices, default)} and implement
    `apply(chunk (H, D) float64, ctx) -> (H, D) float64`; `reset` reseeds and clears state."""

    NAME: ClassVar[str] = ""
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {}

    def __init__(self, **params: Any) -> None:
        values: dict[str, Any] = {}
        for key, (kind, default) in self.PARAMS.items():
            values[key] = default if key not in params else _coerce(self.NAME, key, kind, params[key])
        unknown = set(params) - set(self.PARAMS)
        if unknown:
            raise ValueError(
                f"fault {self.NAME!r} has no parameter(s) {sorted(unknown)}; "
                f"it takes {sorted(self.PARAMS)}"
            )
        self.params = values
        self._validate()
        self.rng = np.random.default_rng(0)

    def _validate(self) -> None:
        """Check parameter ranges (raise ValueError)."""

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        raise NotImplementedError

    def _magnitude(self, abs_key: str, rel_key: str, ctx: FaultContext) -> np.ndarray:
        """(D,) magnitude in env units: the absolute parameter, else rel x scale."""
        value = self.params[abs_key]
        if value is not None:
            return np.full(ctx.scale.shape, float(value))
        return float(self.params[rel_key]) * ctx.scale


def _coerce(fault: str, key: str, kind: Any, value: Any) -> Any:
    if isinstance(kind, tuple):  # choices
        text = str(value)
        if text not in kind:
            raise ValueError(f"fault {fault!r}: {key} must be one of {list(kind)}, got {text!r}")
        return text
    try:
        if kind is int:
            number = float(value)
            if not number.is_integer():
                raise ValueError
            return int(number)
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"fault {fault!r}: {key} must be a {kind.__name__}, got {value!r}") from None


def _first_finite(chunk: np.ndarray) -> np.ndarray:
    """(D,) the first finite value of each column (0 where a column has none): a filter's start."""
    finite = np.isfinite(chunk)
    idx = finite.argmax(axis=0)
    first = chunk[idx, np.arange(chunk.shape[1])]
    return np.where(finite.any(axis=0), first, 0.0)


def _check(cond: bool, fault: str, message: str) -> None:
    if not cond:
        raise ValueError(f"fault {fault!r}: {message}")


class Quantize(Fault):
    NAME = "quantize"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"step": (float, None), "step_rel": (float, 0.125)}

    def _validate(self) -> None:
        step, rel = self.params["step"], self.params["step_rel"]
        _check(step is None or step > 0, self.NAME, "step must be > 0")
        _check(rel > 0, self.NAME, "step_rel must be > 0")

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        step = self._magnitude("step", "step_rel", ctx)
        anchor = ctx.low if ctx.low is not None else 0.0
        return anchor + np.round((chunk - anchor) / step) * step


class Lag(Fault):
    NAME = "lag"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"alpha": (float, 0.15)}

    def _validate(self) -> None:
        _check(0 < self.params["alpha"] <= 1, self.NAME, "alpha must be in (0, 1]")

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        self._y: np.ndarray | None = None

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        alpha = self.params["alpha"]
        k = ctx.k(len(chunk))
        y = _first_finite(chunk) if self._y is None else self._y.copy()
        out = np.empty_like(chunk)
        for t in range(len(chunk)):
            # A non-finite input would poison the filter forever: pass it through, keep the state.
            x = chunk[t]
            bad = ~np.isfinite(x)
            y = np.where(bad, y, y + alpha * (x - y))
            out[t] = np.where(bad, x, y)
            if t == k - 1:
                self._y = y.copy()
        return out


class Stall(Fault):
    NAME = "stall"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"p": (float, 0.03), "steps": (int, 25), "speed": (float, 1.0)}

    def _validate(self) -> None:
        _check(0 <= self.params["p"] <= 1, self.NAME, "p must be in [0, 1]")
        _check(self.params["steps"] >= 1, self.NAME, "steps must be >= 1")
        _check(self.params["speed"] > 0, self.NAME, "speed must be > 0")

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        # (output y, last raw action, frozen steps left)
        self._state: tuple[np.ndarray, np.ndarray, int] | None = None

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        p, steps = self.params["p"], self.params["steps"]
        k = ctx.k(len(chunk))
        if self._state is None:
            y, prev, left = _first_finite(chunk), _first_finite(chunk), 0
        else:
            y, prev, left = self._state[0].copy(), self._state[1], self._state[2]
        # Catch-up speed: the base's own fastest per-joint step in this chunk (x speed), so the
        # output never moves faster than the base: no jump when a freeze ends.
        raw = np.vstack([prev[None, :], chunk])
        with np.errstate(invalid="ignore"):
            steps_abs = np.abs(np.diff(raw, axis=0))
        steps_abs = np.where(np.isfinite(steps_abs), steps_abs, 0.0)
        v = np.maximum(self.params["speed"] * steps_abs.max(axis=0), 1e-3 * ctx.scale)
        draws = self.rng.random(len(chunk))
        out = np.empty_like(chunk)
        for t in range(len(chunk)):
            if left == 0 and draws[t] < p:
                left = steps
            if left > 0:
                left -= 1  # frozen: the output stays where it is
            else:
                x = chunk[t]
                gap = np.where(np.isfinite(x), x - y, 0.0)
                y = y + np.clip(gap, -v, v)
            out[t] = y
            if t == k - 1:
                self._state = (y.copy(), np.where(np.isfinite(chunk[t]), chunk[t], prev), left)
        return out


class StaleChunk(Fault):
    NAME = "chunk"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"every": (int, 3)}

    def _validate(self) -> None:
        _check(self.params["every"] >= 1, self.NAME, "every must be >= 1")

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        self._calls = 0
        self._stale: np.ndarray | None = None

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        if self._calls % self.params["every"] == 0 or self._stale is None or self._stale.shape != chunk.shape:
            self._stale = chunk.copy()
        self._calls += 1
        return self._stale.copy()


class Noise(Fault):
    NAME = "noise"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"sigma": (float, None), "sigma_rel": (float, 0.03),
                                                    "spread": (float, 0.0)}
    _severity = 1.0  # until the first reset

    def _validate(self) -> None:
        sigma = self.params["sigma"]
        _check(sigma is None or sigma >= 0, self.NAME, "sigma must be >= 0")
        _check(self.params["sigma_rel"] >= 0, self.NAME, "sigma_rel must be >= 0")
        _check(0 <= self.params["spread"] < 1, self.NAME, "spread must be in [0, 1)")

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        # Per-episode severity: sigma x U(1 - spread, 1 + spread). A constant sigma gives every
        # episode the same per-step jitter, so no per-step monitor could tell failures apart.
        spread = self.params["spread"]
        self._severity = 1.0 if spread == 0 else float(self.rng.uniform(1.0 - spread, 1.0 + spread))

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        sigma = self._magnitude("sigma", "sigma_rel", ctx) * self._severity
        return chunk + self.rng.standard_normal(chunk.shape) * sigma


class Spike(Fault):
    NAME = "spike"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"p": (float, 0.01), "mag": (float, None), "mag_rel": (float, 0.5),
                                                    "width": (int, 1)}

    def _validate(self) -> None:
        _check(0 <= self.params["p"] <= 1, self.NAME, "p must be in [0, 1]")
        _check(self.params["width"] >= 1, self.NAME, "width must be >= 1")
        mag = self.params["mag"]
        _check(mag is None or mag >= 0, self.NAME, "mag must be >= 0")

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        self._carry: tuple[int, int, float] = (0, 0, 0.0)  # (steps left, joint, offset)

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        mag = self._magnitude("mag", "mag_rel", ctx)
        p, width = self.params["p"], self.params["width"]
        k = ctx.k(len(chunk))
        n, dim = chunk.shape
        draws = self.rng.random(n)
        joints = self.rng.integers(0, dim, n)
        signs = self.rng.choice((-1.0, 1.0), n)
        left, joint, offset = self._carry
        out = chunk.copy()
        for t in range(n):
            if left == 0 and draws[t] < p:
                left, joint, offset = width, int(joints[t]), float(signs[t] * mag[joints[t]])
            if left > 0:
                out[t, joint] += offset
                left -= 1
            if t == k - 1:
                self._carry = (left, joint, offset)
        return out


class NonFinite(Fault):
    NAME = "nan"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"p": (float, 0.01), "length": (int, 3),
                                                    "value": (("nan", "inf", "mix"), "nan"),
                                                    "joints": (("one", "all"), "one")}

    def _validate(self) -> None:
        _check(0 <= self.params["p"] <= 1, self.NAME, "p must be in [0, 1]")
        _check(self.params["length"] >= 1, self.NAME, "length must be >= 1")

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        self._carry: tuple[int, int] = (0, 0)  # (steps left, joint)
        self.burst_starts = 0    # bursts started (Bernoulli successes), for tests and logs
        self.eligible_steps = 0  # steps at which a burst could start (Bernoulli trials)

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        p, length = self.params["p"], self.params["length"]
        k = ctx.k(len(chunk))
        n, dim = chunk.shape
        draws = self.rng.random(n)
        joints = self.rng.integers(0, dim, n)
        kinds = self.rng.random((n, dim))
        left, joint = self._carry
        out = chunk.copy()
        for t in range(n):
            if left == 0:
                self.eligible_steps += 1
                if draws[t] < p:
                    left, joint = length, int(joints[t])
                    self.burst_starts += 1
            if left > 0:
                cols = slice(None) if self.params["joints"] == "all" else slice(joint, joint + 1)
                out[t, cols] = self._values(kinds[t, cols])
                left -= 1
            if t == k - 1:
                self._carry = (left, joint)
        return out

    def _values(self, u: np.ndarray) -> np.ndarray:
        value = self.params["value"]
        if value == "nan":
            return np.full(u.shape, np.nan)
        if value == "inf":
            return np.where(u < 0.5, np.inf, -np.inf)
        return np.where(u < 0.5, np.nan, np.where(u < 0.75, np.inf, -np.inf))


class Slow(Fault):
    NAME = "slow"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"ms": (float, 200.0), "jitter_ms": (float, 0.0)}

    def _validate(self) -> None:
        _check(self.params["ms"] >= 0, self.NAME, "ms must be >= 0")
        _check(self.params["jitter_ms"] >= 0, self.NAME, "jitter_ms must be >= 0")

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        delay_ms = self.params["ms"] + self.rng.uniform(0.0, self.params["jitter_ms"])
        time.sleep(delay_ms / 1000.0)
        return chunk


class Drop(Fault):
    NAME = "drop"
    PARAMS: ClassVar[dict[str, tuple[Any, Any]]] = {"after": (int, 20), "mode": (("close", "abort"), "close")}

    def _validate(self) -> None:
        _check(self.params["after"] >= 0, self.NAME, "after must be >= 0")

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        self._served = 0

    def apply(self, chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
        if self._served >= self.params["after"]:
            self._served = 0
            raise PolicyDisconnect(
                f"synthetic drop fault after {self.params['after']} chunks",
                abort=self.params["mode"] == "abort",
            )
        self._served += 1
        return chunk


FAULTS: dict[str, type[Fault]] = {
    cls.NAME: cls for cls in (Quantize, Lag, Stall, StaleChunk, Noise, Spike, NonFinite, Slow, Drop)
}
