"""Safety contracts: per-joint bounds and per-step rate limits, with a versioned JSON schema.

A contract describes what a robot may be commanded, in **env units** (PushT pixels, ALOHA radians /
normalised gripper), per joint ``j`` of an action vector ``a ∈ R^D``:

* ``lower[j] <= a[j] <= upper[j]``                      (position bounds, finite)
* ``|a_t[j] - a_{t-1}[j]| <= max_delta[j]``              (velocity, units per step; ``inf`` = no limit)
* ``|a_t - 2 a_{t-1} + a_{t-2}|[j] <= max_accel[j]``      (optional, units per step²)
* ``|a_t - 3 a_{t-1} + 3 a_{t-2} - a_{t-3}|[j] <= max_jerk[j]``  (optional, units per step³)

Arrays are stored as read-only float64 copies, so a ``Contract`` is immutable and safe to share
between sessions and threads. JSON form (schema version 1)::

    {"schema_version": 1, "name": "...", "dim": D, "joint_names": [...] | null,
     "lower": [...], "upper": [...], "max_delta": [... | null], "max_accel": [...] | null,
     "max_jerk": [...] | null, "metadata": {...}}

``null`` inside a limit list means "no limit" (``inf``): strict JSON has no infinity.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SCHEMA_VERSION", "Contract"]

SCHEMA_VERSION = 1

_KEYS = frozenset(
    {"schema_version", "name", "dim", "joint_names", "lower", "upper", "max_delta", "max_accel", "max_jerk", "metadata"}
)

ArrayLike = np.ndarray | Sequence[float] | float


def _as_vector(name: str, value: Any, dim: int | None, *, allow_inf: bool) -> np.ndarray:
    """Validate one per-joint vector and return a read-only float64 (D,) copy."""
    if isinstance(value, (str, bytes)):
        raise ValueError(f"contract field {name!r} must be a list of numbers, got a string")
    try:
        # None entries mean "no limit" in the JSON form; only valid for rate limits.
        if allow_inf and isinstance(value, (list, tuple)):
            value = [math.inf if v is None else v for v in value]
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"contract field {name!r} is not a numeric vector: {exc}") from None
    if arr.dtype == object or arr.dtype.kind not in "iuf":
        raise ValueError(f"contract field {name!r} must be real numbers, got dtype {arr.dtype}")
    arr = np.array(arr, dtype=np.float64)  # copy: never alias caller memory
    if arr.ndim != 1:
        raise ValueError(f"contract field {name!r} must be 1-D (one value per joint), got shape {arr.shape}")
    if dim is not None and arr.shape[0] != dim:
        raise ValueError(f"contract field {name!r} has {arr.shape[0]} joints, expected {dim}")
    if np.isnan(arr).any():
        raise ValueError(f"contract field {name!r} contains NaN at joints {np.flatnonzero(np.isnan(arr)).tolist()}")
    if not allow_inf and not np.isfinite(arr).all():
        raise ValueError(f"contract field {name!r} must be finite, bad joints {np.flatnonzero(~np.isfinite(arr)).tolist()}")
    arr.setflags(write=False)
    return arr


def _check_positive(name: str, arr: np.ndarray) -> None:
    bad = np.flatnonzero(~(arr > 0))
    if bad.size:
        raise ValueError(f"contract field {name!r} must be > 0 (use inf / null for no limit); bad joints {bad.tolist()}")


def _limit_to_json(arr: np.ndarray | None) -> list[float | None] | None:
    if arr is None:
        return None
    return [float(v) if math.isfinite(v) else None for v in arr.tolist()]


@dataclass(frozen=True, eq=False)
class Contract:
    """Per-joint safety limits for actions of dimension D (see module docstring for semantics).

    Invariants (checked at construction, ``ValueError`` otherwise): all vectors are (D,), D >= 1;
    ``lower``/``upper`` finite with ``lower <= upper``; rate limits ``> 0`` and not NaN (``inf`` = none);
    ``joint_names`` (if given) are D distinct strings; ``metadata`` is JSON-serialisable (it is stored
    as a deep copy made through JSON, so tuples become lists).
    """

    lower: np.ndarray
    upper: np.ndarray
    max_delta: np.ndarray
    max_accel: np.ndarray | None = None
    max_jerk: np.ndarray | None = None
    joint_names: tuple[str, ...] | None = None
    name: str = "contract"
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        lower = _as_vector("lower", self.lower, None, allow_inf=False)
        dim = lower.shape[0]
        if dim < 1:
            raise ValueError("contract must have at least one joint")
        upper = _as_vector("upper", self.upper, dim, allow_inf=False)
        bad = np.flatnonzero(lower > upper)
        if bad.size:
            raise ValueError(
                f"contract lower > upper at joints {bad.tolist()} "
                f"(lower={lower[bad].tolist()}, upper={upper[bad].tolist()})"
            )
        max_delta = _as_vector("max_delta", self.max_delta, dim, allow_inf=True)
        _check_positive("max_delta", max_delta)
        limits: dict[str, np.ndarray | None] = {}
        for key in ("max_accel", "max_jerk"):
            value = getattr(self, key)
            if value is None:
                limits[key] = None
                continue
            arr = _as_vector(key, value, dim, allow_inf=True)
            _check_positive(key, arr)
            # An all-inf optional limit is the same as no limit; normalise so checks stay cheap.
            limits[key] = None if np.isinf(arr).all() else arr
        names = self.joint_names
        if names is not None:
            if isinstance(names, str) or not all(isinstance(n, str) for n in names):
                raise ValueError("contract joint_names must be a sequence of strings")
            names = tuple(names)
            if len(names) != dim:
                raise ValueError(f"contract has {dim} joints but {len(names)} joint_names")
            if len(set(names)) != dim:
                raise ValueError("contract joint_names must be distinct")
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("contract name must be a non-empty string")
        if not isinstance(self.metadata, Mapping):
            raise ValueError("contract metadata must be a dict")
        try:
            metadata = json.loads(json.dumps(dict(self.metadata), allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"contract metadata must be JSON-serialisable (no NaN/inf, no arrays): {exc}") from None
        for key, value in (
            ("lower", lower),
            ("upper", upper),
            ("max_delta", max_delta),
            ("max_accel", limits["max_accel"]),
            ("max_jerk", limits["max_jerk"]),
            ("joint_names", names),
            ("metadata", metadata),
        ):
            object.__setattr__(self, key, value)

    # ------------------------------------------------------------------ properties
    @property
    def dim(self) -> int:
        """Number of joints D."""
        return int(self.lower.shape[0])

    @property
    def midpoint(self) -> np.ndarray:
        """(D,) centre of the bounds box; the hold target when nothing better is known."""
        return (self.lower + self.upper) / 2.0

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Contract):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]  # mutable-looking fields (dict); equality is by value

    # ------------------------------------------------------------------ constructors
    @classmethod
    def box(
        cls,
        lower: ArrayLike,
        upper: ArrayLike,
        max_delta: ArrayLike = math.inf,
        *,
        dim: int | None = None,
        max_accel: ArrayLike | None = None,
        max_jerk: ArrayLike | None = None,
        joint_names: Sequence[str] | None = None,
        name: str = "contract",
        metadata: dict | None = None,
    ) -> Contract:
        """Build a contract, broadcasting scalars to D joints.

        D is taken from ``dim``, else from the first non-scalar argument; all scalars needs ``dim``.
        """
        values = [lower, upper, max_delta, max_accel, max_jerk]
        if dim is None:
            for v in values:
                if v is not None and np.ndim(v) == 1:
                    dim = len(v)  # type: ignore[arg-type]
                    break
            if dim is None and joint_names is not None:
                dim = len(joint_names)
        if dim is None:
            raise ValueError("Contract.box: all limits are scalars; pass dim=D")

        def bc(name_: str, v: ArrayLike | None) -> np.ndarray | None:
            if v is None:
                return None
            arr = np.asarray(v, dtype=np.float64)
            if arr.ndim == 0:
                return np.full(dim, float(arr))
            return arr  # shape errors are reported by __post_init__

        return cls(
            lower=bc("lower", lower),  # type: ignore[arg-type]
            upper=bc("upper", upper),  # type: ignore[arg-type]
            max_delta=bc("max_delta", max_delta),  # type: ignore[arg-type]
            max_accel=bc("max_accel", max_accel),
            max_jerk=bc("max_jerk", max_jerk),
            joint_names=tuple(joint_names) if joint_names is not None else None,
            name=name,
            metadata=dict(metadata or {}),
        )

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """JSON-safe dict (schema v1): builtins only; ``None`` in a limit list = no limit."""
        return {
            "schema_version": SCHEMA_VERSION,
            "name": self.name,
            "dim": self.dim,
            "joint_names": list(self.joint_names) if self.joint_names is not None else None,
            "lower": [float(v) for v in self.lower.tolist()],
            "upper": [float(v) for v in self.upper.tolist()],
            "max_delta": _limit_to_json(self.max_delta),
            "max_accel": _limit_to_json(self.max_accel),
            "max_jerk": _limit_to_json(self.max_jerk),
            "metadata": json.loads(json.dumps(self.metadata)),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Contract:
        """Inverse of :meth:`to_dict`; validates the schema version, keys, shapes and values.

        Unknown keys are rejected: a misspelt limit (``"max_acel"``) must not be silently dropped.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"contract must be a JSON object, got {type(d).__name__}")
        version = d.get("schema_version")
        if version != SCHEMA_VERSION:
            raise ValueError(f"unsupported contract schema_version {version!r} (this version reads {SCHEMA_VERSION})")
        unknown = sorted(set(d) - _KEYS)
        if unknown:
            raise ValueError(f"unknown contract keys {unknown}; allowed: {sorted(_KEYS)}")
        for key in ("lower", "upper", "max_delta"):
            if key not in d:
                raise ValueError(f"contract is missing required key {key!r}")
        contract = cls(
            lower=d["lower"],
            upper=d["upper"],
            max_delta=d["max_delta"],
            max_accel=d.get("max_accel"),
            max_jerk=d.get("max_jerk"),
            joint_names=tuple(d["joint_names"]) if d.get("joint_names") is not None else None,
            name=d.get("name", "contract"),
            metadata=d.get("metadata") or {},
        )
        if "dim" in d and d["dim"] != contract.dim:
            raise ValueError(f"contract 'dim' is {d['dim']!r} but the limit vectors have {contract.dim} joints")
        return contract

    def to_json(self, path: str | os.PathLike[str] | None = None, *, indent: int | None = 2) -> str:
        """Serialise to strict JSON text; if ``path`` is given also write it there (atomically)."""
        text = json.dumps(self.to_dict(), indent=indent, allow_nan=False)
        if path is not None:
            path = os.fspath(path)
            tmp = f"{path}.tmp-{os.getpid()}"
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.write("\n")
            os.replace(tmp, path)  # a reader never sees a half-written contract
        return text

    @classmethod
    def from_json(cls, text: str) -> Contract:
        """Parse JSON text produced by :meth:`to_json`."""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"contract is not valid JSON: {exc}") from None
        return cls.from_dict(d)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Contract:
        """Read and validate a contract JSON file."""
        with open(os.fspath(path), encoding="utf-8") as fh:
            text = fh.read()
        try:
            return cls.from_json(text)
        except ValueError as exc:
            raise ValueError(f"{os.fspath(path)}: {exc}") from None
