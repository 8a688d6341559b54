"""Contract: validation, immutability, JSON schema round trip (v2 tiers and v1 upgrade: test_contract_v2.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from safecontract.proxy.contract.model import SCHEMA_VERSION, Contract


def make(**kw) -> Contract:
    base = dict(lower=[-1.0, 0.0, -2.0], upper=[1.0, 5.0, 2.0], max_delta=[0.1, math.inf, 0.5])
    base.update(kw)
    return Contract(**base)


def test_arrays_are_float64_readonly_copies() -> None:
    lower = np.array([-1.0, 0.0, -2.0])
    c = make(lower=lower)
    lower[0] = 99.0
    assert c.lower[0] == -1.0  # no aliasing of caller memory
    assert c.lower.dtype == np.float64 and c.dim == 3
    with pytest.raises(ValueError):
        c.lower[0] = 3.0  # read-only
    np.testing.assert_array_equal(c.midpoint, [0.0, 2.5, 0.0])


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(lower=[0.0, 0.0, 3.0]), "lower > upper at joints \\[2\\]"),
        (dict(upper=[1.0, 5.0]), "has 2 joints, expected 3"),
        (dict(lower=[[0.0, 0.0, 0.0]]), "must be 1-D"),
        (dict(lower=[-1.0, math.nan, -2.0]), "NaN"),
        (dict(upper=[1.0, math.inf, 2.0]), "must be finite"),
        (dict(max_delta=[0.1, 0.0, 0.5]), "must be > 0"),
        (dict(max_delta=[0.1, -1.0, 0.5]), "must be > 0"),
        (dict(max_accel=[0.1, 0.1]), "has 2 joints"),
        (dict(max_jerk=[0.1, math.nan, 1.0]), "NaN"),
        (dict(lower=["a", "b", "c"]), "real numbers"),
        (dict(lower=[True, False, True]), "real numbers"),
        (dict(joint_names=("a", "b")), "3 joints but 2 joint_names"),
        (dict(joint_names=("a", "a", "b")), "distinct"),
        (dict(name=""), "name"),
        (dict(metadata={"x": np.arange(3)}), "JSON-serialisable"),
        (dict(metadata={"x": math.nan}), "JSON-serialisable"),
        (dict(lower=[], upper=[], max_delta=[]), "at least one joint"),
    ],
)
def test_validation_errors(kw: dict, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        make(**kw)


def test_lower_equal_upper_is_allowed_and_inf_optional_limit_normalised() -> None:
    c = make(lower=[1.0, 0.0, -2.0], max_accel=[math.inf] * 3, max_jerk=[1.0, math.inf, 2.0])
    assert c.max_accel is None  # all-inf optional limit == no limit
    assert c.max_jerk is not None and math.isinf(c.max_jerk[1])


def test_box_broadcasts_scalars() -> None:
    c = Contract.box(-1.0, 1.0, 0.2, dim=4, max_accel=0.05)
    assert c.dim == 4
    np.testing.assert_array_equal(c.max_accel, [0.05] * 4)
    c2 = Contract.box([-1.0, -2.0], 2.0, joint_names=["x", "y"])
    np.testing.assert_array_equal(c2.upper, [2.0, 2.0])
    assert np.isinf(c2.max_delta).all()
    with pytest.raises(ValueError, match="pass dim"):
        Contract.box(-1.0, 1.0, 0.1)


def test_json_round_trip_strict_json(tmp_path) -> None:
    c = make(max_accel=[0.01, 0.02, 0.03], joint_names=("a", "b", "c"), name="arm",
             metadata={"source": "test", "nested": {"k": [1, 2]}})
    d = c.to_dict()
    assert d["schema_version"] == SCHEMA_VERSION
    assert d["max_delta"] == [0.1, None, 0.5]  # inf -> null: strict JSON has no Infinity
    assert d["max_jerk"] is None
    text = json.dumps(d, allow_nan=False)  # JSON-safe builtins only
    assert Contract.from_dict(json.loads(text)) == c
    path = tmp_path / "c.json"
    c.to_json(path)
    back = Contract.load(path)
    assert back == c and back.joint_names == ("a", "b", "c") and math.isinf(back.max_delta[1])
    assert back.metadata == {"source": "test", "nested": {"k": [1, 2]}}
    assert Contract.from_json(c.to_json()) == c


def test_metadata_is_a_deep_copy() -> None:
    meta = {"k": [1, 2]}
    c = make(metadata=meta)
    meta["k"].append(3)
    assert c.metadata == {"k": [1, 2]}


@pytest.mark.parametrize(
    "mutate, msg",
    [
        (lambda d: d.update(schema_version=3), "schema_version"),  # v2 is current; v1 converts (test_contract_v2)
        (lambda d: d.pop("schema_version"), "schema_version"),
        (lambda d: d.update(max_acel=[1, 1, 1]), "unknown contract keys \\['max_acel'\\]"),
        (lambda d: d.pop("upper"), "missing required key 'upper'"),
        (lambda d: d.update(dim=4), "'dim' is 4"),
        (lambda d: d.update(lower=[0.0, 0.0, 9.0]), "lower > upper"),
        (lambda d: d.update(max_delta="fast"), "list of numbers"),
    ],
)
def test_from_dict_rejects_bad_documents(mutate, msg: str) -> None:
    d = make().to_dict()
    mutate(d)
    with pytest.raises(ValueError, match=msg):
        Contract.from_dict(d)


def test_load_reports_path_and_bad_json(tmp_path) -> None:
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match=r"bad\.json.*not valid JSON"):
        Contract.load(p)
    with pytest.raises(ValueError, match="JSON object"):
        Contract.from_dict([1, 2])  # type: ignore[arg-type]


def test_equality_is_by_value() -> None:
    assert make() == make()
    assert make() != make(name="other")
    assert make() != make(max_delta=[0.1, 1.0, 0.5])
