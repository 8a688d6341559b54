"""The body of ``POST /v1/contracts/{name}/calibrate``: validating it (JSON or msgpack-numpy, parsed
by ``jobs.parse_object``) into ``calibrate_contract(episodes, **kwargs)`` arguments. Anything wrong
is a 422 (``jobs.JobError``) with a message that says what; nothing is guessed. It runs inside the
calibrate job (a worker thread, or the job process for a large body), never on the event loop.

Keys: ``episodes`` (required: ``[{"actions": [[..], ..], ...}]`` or bare (T, D) arrays; other
keys of an episode record are ignored), ``alpha`` (0..1 open, default 0.05), ``seed`` (int >= 0,
default 0), ``envelope`` (``{"lower": [D], "upper": [D]}``), ``cal_fraction`` (0..1 open),
``velocity_percentile`` (0..100], ``joint_names`` ([D] strings), ``beta`` (0..1 open: the
episode-level false-alarm budget) and ``state_key`` (the observation key holding the robot's own
position). Optional keys are passed on only when given.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from safecontract.proxy.service.jobs import JobError
from safecontract.wire import msgpack_numpy as wire

# A msgpack body carries episodes as ndarrays: many of them, so wider than a robot frame's limits.
MSGPACK_LIMITS = wire.WireLimits(max_frame_bytes=1 << 40, max_container_len=1 << 20, max_containers=1 << 20,
                                 max_items=1 << 22, max_elements=1 << 28)
CALIBRATE_KEYS = frozenset({"episodes", "alpha", "seed", "envelope", "cal_fraction", "velocity_percentile",
                            "joint_names", "beta", "state_key"})
MAX_STATE_KEY_CHARS = 256

OPENAPI_REQUEST_BODY: dict[str, Any] = {
    "required": True,
    "content": {
        "application/json": {
            "schema": {
                "type": "object",
                "required": ["episodes"],
                "properties": {
                    "episodes": {
                        "type": "array",
                        "items": {"type": "object", "properties": {"actions": {"type": "array"}}},
                    },
                    "alpha": {"type": "number", "default": 0.05},
                    "seed": {"type": "integer", "default": 0},
                    "envelope": {
                        "type": "object",
                        "properties": {"lower": {"type": "array"}, "upper": {"type": "array"}},
                    },
                    "cal_fraction": {"type": "number"},
                    "velocity_percentile": {"type": "number"},
                    "joint_names": {"type": "array", "items": {"type": "string"}},
                    "beta": {"type": "number", "description": "episode-level false-alarm budget, in (0, 1)"},
                    "state_key": {"type": "string", "description": "observation key of the robot's own position"},
                },
            }
        },
        "application/msgpack": {
            "schema": {"type": "string", "format": "binary",
                       "description": "msgpack-numpy, episodes as (T, D) ndarrays"}
        },
    },
}


def parse_calibration(body: dict[str, Any]) -> tuple[list[np.ndarray], dict[str, Any]]:
    """(episodes as (T_i, D) float64, keyword args for calibrate_contract); 422 on anything wrong."""
    unknown = sorted(set(body) - CALIBRATE_KEYS)
    if unknown:
        raise _fail(f"unknown keys {unknown}; allowed: {sorted(CALIBRATE_KEYS)}")
    episodes = _episodes(body.get("episodes"))
    dim = episodes[0].shape[1]
    kwargs: dict[str, Any] = {"alpha": _number(body, "alpha", 0.05, 0.0, 1.0, lo_open=True, hi_open=True)}
    optional = {
        "cal_fraction": _number(body, "cal_fraction", None, 0.0, 1.0, lo_open=True, hi_open=True),
        "velocity_percentile": _number(body, "velocity_percentile", None, 0.0, 100.0, lo_open=True, hi_open=False),
        "beta": _number(body, "beta", None, 0.0, 1.0, lo_open=True, hi_open=True),
        "state_key": _state_key(body.get("state_key")),
    }
    kwargs.update({k: v for k, v in optional.items() if v is not None})
    seed = body.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**63:
        raise _fail("seed must be a non-negative integer")
    kwargs["seed"] = int(seed)
    env = body.get("envelope")
    if env is not None:
        kwargs["envelope"] = _envelope(env, dim)
    names = body.get("joint_names")
    if names is not None:
        if not isinstance(names, list) or len(names) != dim or not all(isinstance(n, str) for n in names):
            raise _fail(f"joint_names must be a list of {dim} strings")
        kwargs["joint_names"] = tuple(names)
    return episodes, kwargs


def _fail(msg: str) -> JobError:
    return JobError(422, msg)


def _episodes(eps: Any) -> list[np.ndarray]:
    if not isinstance(eps, list) or not eps:
        raise _fail("episodes must be a non-empty list")
    episodes: list[np.ndarray] = []
    for i, ep in enumerate(eps):
        where = f"episodes[{i}]"
        if isinstance(ep, dict):
            # Other keys of an episode record (seed, success, steps, coverage, ...: what
            # `safecontract record-demos` writes) are ignored, as offline calibration does.
            if "actions" not in ep:
                raise _fail(f"{where} must be {{'actions': [[...], ...], ...}} (or a bare array)")
            ep = ep["actions"]
        episodes.append(_as_matrix(ep, where))
    dim = episodes[0].shape[1]
    for i, ep in enumerate(episodes):
        if ep.shape[1] != dim:
            raise _fail(f"episodes[{i}] has {ep.shape[1]} action dims, episodes[0] has {dim}")
    return episodes


def _as_matrix(value: Any, where: str) -> np.ndarray:
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise _fail(f"{where}: actions must be numeric, got dtype {value.dtype.str}")
        arr = value.astype(np.float64)
    else:
        if not isinstance(value, list):
            raise _fail(f"{where}: actions must be a list of rows ([[a0, a1, ...], ...])")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (ValueError, TypeError):
            raise _fail(f"{where}: actions must be a rectangular list of numbers") from None
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 1:
        raise _fail(f"{where}: actions must be (T, D) with T >= 2 and D >= 1, got shape {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise _fail(f"{where}: actions contain NaN or Inf")
    return arr


def _number(body: dict[str, Any], key: str, default: float | None, lo: float, hi: float, *,
            lo_open: bool, hi_open: bool) -> float | None:
    if key not in body or body[key] is None:
        return default
    v = body[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(float(v)):
        raise _fail(f"{key} must be a finite number")
    v = float(v)
    if (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi):
        raise _fail(f"{key} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}, got {v:g}")
    return v


def _state_key(value: Any) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value or len(value) > MAX_STATE_KEY_CHARS or not value.isprintable():
        raise _fail(f"state_key must be a non-empty printable string of at most {MAX_STATE_KEY_CHARS} characters "
                    "(the observation key holding the robot's position, e.g. 'observation.state')")
    return value


def _envelope(env: Any, dim: int) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(env, dict) or set(env) != {"lower", "upper"}:
        raise _fail("envelope must be {'lower': [...], 'upper': [...]} with one value per action dim")
    bounds = []
    for side in ("lower", "upper"):
        try:
            b = np.asarray(env[side], dtype=np.float64)
        except (ValueError, TypeError):
            raise _fail(f"envelope.{side} must be a list of numbers") from None
        if b.shape != (dim,) or not np.isfinite(b).all():
            raise _fail(f"envelope.{side} must be {dim} finite numbers")
        bounds.append(b)
    if np.any(bounds[0] > bounds[1]):
        raise _fail("envelope.lower must be <= envelope.upper")
    return bounds[0], bounds[1]
