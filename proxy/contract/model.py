"""Safety contracts, schema v2: a HARD tier that is enforced and a SOFT tier that is only monitored.

Hard tier (the dataclass's top-level limits, enforced by clip / scale / reject), in **env units**
(PushT pixels, ALOHA radians / normalised gripper), per joint ``j`` of an action vector ``a ∈ R^D``:

* ``lower[j] <= a[j] <= upper[j]``                      (position bounds, finite: the robot envelope)
* ``|a_t[j] - a_{t-1}[j]| <= max_delta[j]``              (velocity, units per step; ``inf`` = no limit)
* ``|a_t - 2 a_{t-1} + a_{t-2}|[j] <= max_accel[j]``      (optional, units per step²)
* ``|a_t - 3 a_{t-1} + 3 a_{t-2} - a_{t-3}|[j] <= max_jerk[j]``  (optional, units per step³)

Soft tier (``soft``, a :class:`~safecontract.proxy.contract.tiers.SoftTier`): the α-conformal box, a
soft velocity (and acceleration) limit and the conformal scorer. It drives p-values, the monitors
and the alarm and never changes an action; it must lie inside the hard tier. ``state_key`` names the
observation key holding the robot's current position in action units (the hold target before any
action was executed). ``alarm`` (:class:`~safecontract.proxy.contract.tiers.AlarmCalibration`)
holds the episode-calibrated alarm threshold and its β.

Arrays are stored as read-only float64 copies, so a ``Contract`` is immutable and safe to share
between sessions and threads. JSON form (schema version 2)::

    {"schema_version": 2, "name": "...", "dim": D, "joint_names": [...] | null, "state_key": "..." | null,
     "lower": [...], "upper": [...], "max_delta": [... | null], "max_accel": [...] | null,
     "max_jerk": [...] | null,
     "soft": {"lower", "upper", "max_delta", "max_accel", "alpha", "conformal"} | null,
     "alarm": {"kind", "threshold", "beta", "n_episodes", "holdout_rate", "params"} | null,
     "metadata": {...}}

``null`` inside a limit list means "no limit" (``inf``): strict JSON has no infinity.

Schema v1 documents (no tiers) still load, converted explicitly by :func:`upgrade_v1`: their
bounds become the hard AND the soft tier (so enforcement and signals are unchanged), the scorer
moves from ``metadata["conformal"]`` into the soft tier, there is no alarm calibration (the guard
then uses the per-frame computed-ARL detector, as v1 did), and the notice is kept in
``metadata["schema_notice"]`` and issued as a :class:`ContractUpgradeWarning`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safecontract.proxy.contract.tiers import AlarmCalibration, SoftTier, as_vector, check_positive, limit_to_json

__all__ = ["SCHEMA_VERSION", "AlarmCalibration", "Contract", "ContractUpgradeWarning", "SoftTier", "upgrade_v1"]

SCHEMA_VERSION = 2

_V1_KEYS = frozenset(
    {"schema_version", "name", "dim", "joint_names", "lower", "upper", "max_delta", "max_accel", "max_jerk", "metadata"}
)
_KEYS = _V1_KEYS | {"soft", "state_key", "alarm"}


class ContractUpgradeWarning(UserWarning):
    """A contract document of an older schema was converted on load (see ``metadata["schema_notice"]``)."""


ArrayLike = np.ndarray | Sequence[float] | float


@dataclass(frozen=True, eq=False)
class Contract:
    """Per-joint safety limits for actions of dimension D (see module docstring for semantics).

    Invariants (checked at construction, ``ValueError`` otherwise): all vectors are (D,), D >= 1;
    ``lower``/``upper`` finite with ``lower <= upper``; rate limits ``> 0`` and not NaN (``inf`` = none);
    ``joint_names`` (if given) are D distinct strings; ``metadata`` is JSON-serialisable (it is stored
    as a deep copy made through JSON, so tuples become lists); ``soft`` (if given) has D joints and
    lies inside the hard tier (box, velocity, acceleration); ``state_key`` is a non-empty string.
    """

    lower: np.ndarray
    upper: np.ndarray
    max_delta: np.ndarray
    max_accel: np.ndarray | None = None
    max_jerk: np.ndarray | None = None
    joint_names: tuple[str, ...] | None = None
    name: str = "contract"
    metadata: dict = field(default_factory=dict)
    soft: SoftTier | None = None
    state_key: str | None = None
    alarm: AlarmCalibration | None = None

    def __post_init__(self) -> None:
        lower = as_vector("lower", self.lower, None, allow_inf=False)
        dim = lower.shape[0]
        if dim < 1:
            raise ValueError("contract must have at least one joint")
        upper = as_vector("upper", self.upper, dim, allow_inf=False)
        bad = np.flatnonzero(lower > upper)
        if bad.size:
            raise ValueError(
                f"contract lower > upper at joints {bad.tolist()} "
                f"(lower={lower[bad].tolist()}, upper={upper[bad].tolist()})"
            )
        max_delta = as_vector("max_delta", self.max_delta, dim, allow_inf=True)
        check_positive("max_delta", max_delta)
        limits: dict[str, np.ndarray | None] = {}
        for key in ("max_accel", "max_jerk"):
            value = getattr(self, key)
            if value is None:
                limits[key] = None
                continue
            arr = as_vector(key, value, dim, allow_inf=True)
            check_positive(key, arr)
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
        if self.state_key is not None and (not isinstance(self.state_key, str) or not self.state_key):
            raise ValueError(f"contract state_key must be a non-empty string or None, got {self.state_key!r}")
        if self.alarm is not None and not isinstance(self.alarm, AlarmCalibration):
            raise ValueError("contract alarm must be an AlarmCalibration or None")
        if self.soft is not None:
            _check_soft_inside_hard(self.soft, lower, upper, max_delta, limits["max_accel"])
        if self.alarm is not None:
            _check_alarm(self.alarm, self.soft, dim)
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
        """(D,) centre of the hard bounds box (never a hold target of the guard: it would be a jump)."""
        return (self.lower + self.upper) / 2.0

    @property
    def soft_limits(self) -> SoftTier:
        """The soft tier, or, for a contract without one, the hard limits read as a soft tier (no scorer)."""
        if self.soft is not None:
            return self.soft
        return SoftTier(self.lower, self.upper, self.max_delta, self.max_accel)

    @property
    def beta(self) -> float | None:
        """Target per-episode false-alarm probability of the calibrated alarm (None without one)."""
        return None if self.alarm is None else self.alarm.beta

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
        soft: SoftTier | None = None,
        state_key: str | None = None,
        alarm: AlarmCalibration | None = None,
    ) -> Contract:
        """Build a contract, broadcasting scalars to D joints (the limits given are the hard tier).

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
            soft=soft,
            state_key=state_key,
            alarm=alarm,
        )

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """JSON-safe dict (schema v2): builtins only; ``None`` in a limit list = no limit."""
        return {
            "schema_version": SCHEMA_VERSION,
            "name": self.name,
            "dim": self.dim,
            "joint_names": list(self.joint_names) if self.joint_names is not None else None,
            "state_key": self.state_key,
            "lower": [float(v) for v in self.lower.tolist()],
            "upper": [float(v) for v in self.upper.tolist()],
            "max_delta": limit_to_json(self.max_delta),
            "max_accel": limit_to_json(self.max_accel),
            "max_jerk": limit_to_json(self.max_jerk),
            "soft": None if self.soft is None else self.soft.to_dict(),
            "alarm": None if self.alarm is None else self.alarm.to_dict(),
            "metadata": json.loads(json.dumps(self.metadata)),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Contract:
        """Inverse of :meth:`to_dict`; validates the schema version, keys, shapes and values.

        Unknown keys are rejected at every level: a misspelt limit (``"max_acel"``) must not be
        silently dropped. A schema v1 document is converted by :func:`upgrade_v1` (with a
        :class:`ContractUpgradeWarning`); any other version is an error.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"contract must be a JSON object, got {type(d).__name__}")
        version = d.get("schema_version")
        if version == 1 and not isinstance(version, bool):
            d, notice = upgrade_v1(d)
            warnings.warn(notice, ContractUpgradeWarning, stacklevel=2)
        elif version != SCHEMA_VERSION or isinstance(version, bool):
            raise ValueError(f"unsupported contract schema_version {version!r} "
                             f"(this version reads 1 and {SCHEMA_VERSION})")
        unknown = sorted(set(d) - _KEYS)
        if unknown:
            raise ValueError(f"unknown contract keys {unknown}; allowed: {sorted(_KEYS)}")
        for key in ("lower", "upper", "max_delta"):
            if key not in d:
                raise ValueError(f"contract is missing required key {key!r}")
        names = d.get("joint_names")
        if names is not None and not isinstance(names, (list, tuple)):
            raise ValueError("contract joint_names must be a list of strings or null")
        metadata = d.get("metadata")
        if metadata is not None and not isinstance(metadata, Mapping):
            raise ValueError("contract metadata must be an object")
        # The hard tier first, so its errors are reported as such (also for a converted v1 document,
        # whose soft tier is a copy of it); then the soft tier, the state key and the alarm.
        hard = cls(
            lower=d["lower"],
            upper=d["upper"],
            max_delta=d["max_delta"],
            max_accel=d.get("max_accel"),
            max_jerk=d.get("max_jerk"),
            joint_names=tuple(names) if names is not None else None,
            name=d.get("name", "contract"),
            metadata=metadata or {},
        )
        contract = dataclasses.replace(
            hard,
            soft=None if d.get("soft") is None else SoftTier.from_dict(d["soft"]),
            state_key=d.get("state_key"),
            alarm=None if d.get("alarm") is None else AlarmCalibration.from_dict(d["alarm"]),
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


def upgrade_v1(d: Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    """Convert a schema v1 document to v2; returns (v2 document, notice). Validation happens after.

    Rule: v1 bounds and rate limits become the hard tier AND the soft tier, so enforcement and the
    signals are exactly what v1 gave; ``metadata["conformal"]`` becomes the soft tier's scorer (its α
    from ``metadata["calibration"]["alpha"]`` when present); no alarm calibration and no state key.
    """
    unknown = sorted(set(d) - _V1_KEYS)
    if unknown:
        raise ValueError(f"unknown contract keys {unknown} for schema_version 1; allowed: {sorted(_V1_KEYS)}")
    raw_meta = d.get("metadata")
    metadata = dict(raw_meta) if isinstance(raw_meta, Mapping) else ({} if raw_meta is None else raw_meta)
    conformal = metadata.pop("conformal", None) if isinstance(metadata, dict) else None
    calib = metadata.get("calibration") if isinstance(metadata, dict) else None
    alpha = calib.get("alpha") if isinstance(calib, Mapping) else None
    notice = (f"contract {d.get('name', 'contract')!r} uses schema v1 and was converted to v2: its bounds are now "
              "both the enforced hard tier and the monitored soft tier, and it has no episode-calibrated alarm "
              "(the per-frame computed-ARL detector is used). Recalibrate from demonstrations "
              "(`safecontract calibrate` or POST /v1/contracts/{name}/calibrate) for a robot-envelope hard tier, "
              "a conformal soft tier and an alarm with a per-episode guarantee.")
    if isinstance(metadata, dict):
        metadata["schema_notice"] = notice
    out = {k: v for k, v in d.items() if k != "metadata"}
    out.update(schema_version=SCHEMA_VERSION, metadata=metadata, state_key=None, alarm=None,
               soft={"lower": d.get("lower"), "upper": d.get("upper"), "max_delta": d.get("max_delta"),
                     "max_accel": d.get("max_accel"), "alpha": alpha, "conformal": conformal})
    return out, notice


def _check_soft_inside_hard(soft: SoftTier, lower: np.ndarray, upper: np.ndarray, max_delta: np.ndarray,
                            max_accel: np.ndarray | None) -> None:
    """The soft tier is a tighter, monitored view of the hard one; a soft limit outside it is a mistake."""
    if not isinstance(soft, SoftTier):
        raise ValueError("contract soft must be a SoftTier or None")
    if soft.dim != lower.shape[0]:
        raise ValueError(f"contract soft tier has {soft.dim} joints, expected {lower.shape[0]}")
    for what, bad in (("soft.lower < lower", soft.lower < lower), ("soft.upper > upper", soft.upper > upper),
                      ("soft.max_delta > max_delta", soft.max_delta > max_delta)):
        if bad.any():
            raise ValueError(f"contract {what} at joints {np.flatnonzero(bad).tolist()}: the soft tier must lie "
                             "inside the hard tier")
    if max_accel is not None and soft.max_accel is not None and (soft.max_accel > max_accel).any():
        raise ValueError(f"contract soft.max_accel > max_accel at joints "
                         f"{np.flatnonzero(soft.max_accel > max_accel).tolist()}: the soft tier must lie inside "
                         "the hard tier")


def _check_alarm(alarm: AlarmCalibration, soft: SoftTier | None, dim: int) -> None:
    """An episode-calibrated alarm must carry parameters the guard can rebuild its statistic from."""
    if alarm.kind != "episode_cusum":
        return
    from safecontract.proxy.alarm.episode_alarm import (
        EvidenceModel,  # numpy-only; imported late to keep contract.py light
    )

    model = EvidenceModel.from_params(alarm.params or {}, soft.scorer if soft is not None else None)
    if model.dim != dim:
        raise ValueError(f"contract alarm.params are for {model.dim} joints, the contract has {dim}")
