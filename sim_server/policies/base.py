"""The ChunkPolicy protocol every served policy implements, its helpers, and two scripted policies.

A ChunkPolicy maps one wire observation (a dict of numpy values, see DESIGN.md) to one action
chunk `(H, D)` in env units. It is stateful per episode: `reset(seed)` starts an episode and makes
everything that follows deterministic. Policies are not required to be thread-safe; the policy
server serialises calls.

Metadata (sent as the openpi metadata frame) is a JSON/msgpack-safe dict with at least
`policy` (str), `action_dim` (D), `action_horizon` (H) and `obs_keys` (list of str the policy
reads; empty = none). Optional keys used elsewhere: `action_low` / `action_high` (length-D lists,
env units: the range the policy's actions are meant to span; fault profiles scale their defaults
by it), `dt` (s per step), `description`.

Scripted test policies (deterministic, no observation needed, useful for demos and benchmarks):

- `sine` (`SinePolicy`): a smooth per-joint sinusoid `center + amplitude * sin(2 pi t / period + phase)`
  with the step counter `t` advancing by `stride` per chunk (default H, i.e. the robot executes the
  whole chunk). `reset(seed)` restarts at t = 0 with per-joint phases drawn from `seed`.
- `hold` (`HoldPolicy`): repeats a constant target; with `track_state=True` it holds the latest
  `observation.state` when its length is D (a "do nothing" policy for latency benchmarks).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from safecontract.wire.json_safe import json_safe

__all__ = [
    "ChunkPolicy",
    "HoldPolicy",
    "PolicyDisconnect",
    "PolicyInputError",
    "SinePolicy",
    "as_chunk",
    "make_metadata",
    "to_jsonable",
]


class PolicyInputError(ValueError):
    """The observation cannot be used (missing key, wrong shape). The message is safe to send to
    the peer: it must name keys and shapes only, never echo values."""


class PolicyDisconnect(Exception):
    """Raised by `infer` to make the server drop the connection (the synthetic `drop` fault).

    `abort=True` asks for an abrupt TCP abort (no close frame), otherwise a close 1011 is sent.
    """

    def __init__(self, message: str = "policy disconnected", *, abort: bool = False) -> None:
        super().__init__(message)
        self.abort = abort


@runtime_checkable
class ChunkPolicy(Protocol):
    """What the policy server serves. See the module docstring for the metadata keys."""

    metadata: dict

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode; `seed` makes the episode deterministic."""

    def infer(self, obs: dict) -> np.ndarray:
        """Return the next action chunk, shape (action_horizon, action_dim), float, env units."""


def to_jsonable(value: Any) -> Any:
    """Metadata-safe builtins (msgpack carries NaN/Inf, so they are kept)."""
    return json_safe(value, keep_nonfinite=True)


def make_metadata(policy: str, action_dim: int, action_horizon: int, obs_keys: Sequence[str] = (),
                  **extra: Any) -> dict:
    """Build a ChunkPolicy metadata dict (JSON/msgpack-safe) and validate the required fields."""
    if not isinstance(action_dim, (int, np.integer)) or action_dim < 1:
        raise ValueError(f"action_dim must be a positive int, got {action_dim!r}")
    if not isinstance(action_horizon, (int, np.integer)) or action_horizon < 1:
        raise ValueError(f"action_horizon must be a positive int, got {action_horizon!r}")
    meta: dict[str, Any] = {
        "policy": str(policy),
        "action_dim": int(action_dim),
        "action_horizon": int(action_horizon),
        "obs_keys": [str(k) for k in obs_keys],
    }
    for key, value in extra.items():
        if value is not None:
            meta[key] = to_jsonable(value)
    for key in ("action_low", "action_high"):
        if key in meta and len(meta[key]) != action_dim:
            raise ValueError(f"{key} must have action_dim={action_dim} entries")
    return meta


def as_chunk(actions: Any, horizon: int, dim: int) -> np.ndarray:
    """Validate a policy output: an (horizon, dim) float array (NaN allowed: faults inject it).

    Integer/bool outputs are refused rather than cast: an integer chunk usually means a bug.
    """
    arr = np.asarray(actions)
    if arr.dtype.kind != "f":
        raise ValueError(f"policy returned dtype {arr.dtype}, expected a float dtype")
    if arr.shape != (horizon, dim):
        raise ValueError(f"policy returned shape {arr.shape}, expected ({horizon}, {dim})")
    return arr


def _vector(value: float | Sequence[float] | np.ndarray, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(dim, float(arr))
    if arr.shape != (dim,):
        raise ValueError(f"{name} must be a scalar or have {dim} entries, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


class SinePolicy:
    """Smooth deterministic sinusoid per joint (test/demo policy, no observation needed).

    a[t, j] = center[j] + amplitude[j] * sin(2 pi t / period + phase[j]), t = global step.
    Defaults fit PushT (pixels): center 256, amplitude 100, period 60 steps.
    """

    def __init__(self, action_dim: int = 2, horizon: int = 16, *, period: float = 60.0,
                 amplitude: float | Sequence[float] = 100.0, center: float | Sequence[float] = 256.0,
                 stride: int | None = None, seed: int = 0, dtype: str = "float64") -> None:
        if period <= 0:
            raise ValueError("period must be > 0 (steps)")
        if stride is not None and stride < 1:
            raise ValueError("stride must be >= 1")
        self.dim = int(action_dim)
        self.horizon = int(horizon)
        self.period = float(period)
        self.amplitude = _vector(amplitude, self.dim, "amplitude")
        self.center = _vector(center, self.dim, "center")
        self.stride = int(stride) if stride is not None else self.horizon
        self.dtype = np.dtype(dtype)
        if self.dtype.kind != "f":
            raise ValueError("dtype must be a float dtype")
        amp = np.abs(self.amplitude)
        self.metadata = make_metadata(
            "sine", self.dim, self.horizon, (),
            action_low=self.center - amp, action_high=self.center + amp,
            description="scripted sinusoid (test policy)",
        )
        self._seed = seed
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart at step 0; phases are drawn from `seed` (the constructor seed if None)."""
        rng = np.random.default_rng(self._seed if seed is None else seed)
        self._phase = rng.uniform(0.0, 2.0 * np.pi, self.dim)
        self._t = 0

    def infer(self, obs: dict) -> np.ndarray:
        """(H, D) chunk for steps t..t+H-1; then t advances by `stride`."""
        t = self._t + np.arange(self.horizon, dtype=np.float64)[:, None]
        chunk = self.center + self.amplitude * np.sin(2.0 * np.pi * t / self.period + self._phase)
        self._t += self.stride
        return chunk.astype(self.dtype, copy=False)


class HoldPolicy:
    """Constant chunks: `value` repeated, or the current `observation.state` (track_state=True)."""

    def __init__(self, action_dim: int = 2, horizon: int = 16, *,
                 value: float | Sequence[float] = 256.0, track_state: bool = False,
                 state_key: str = "observation.state") -> None:
        self.dim = int(action_dim)
        self.horizon = int(horizon)
        self.value = _vector(value, self.dim, "value")
        self.track_state = bool(track_state)
        self.state_key = state_key
        self.metadata = make_metadata(
            "hold", self.dim, self.horizon, [state_key] if track_state else [],
            action_low=self.value, action_high=self.value,
            description="scripted constant hold (test policy)",
        )
        self._target = self.value.copy()

    def reset(self, seed: int | None = None) -> None:
        """Forget the tracked state (the seed is irrelevant: the policy is deterministic)."""
        self._target = self.value.copy()

    def infer(self, obs: dict) -> np.ndarray:
        if self.track_state:
            state = obs.get(self.state_key)
            if state is None:
                raise PolicyInputError(f"observation lacks {self.state_key!r}")
            state = np.asarray(state, dtype=np.float64)
            if state.shape != (self.dim,):
                raise PolicyInputError(f"{self.state_key!r} has shape {state.shape}, expected ({self.dim},)")
            self._target = state.copy()
        return np.repeat(self._target[None, :], self.horizon, axis=0)
