"""wire/json_numpy.py against the real json-numpy package (what OpenVLA's deploy.py and its client use)."""

from __future__ import annotations

import json

import json_numpy
import numpy as np
import pytest

from safecontract.wire.json_numpy import dumps_array, loads_action
from safecontract.wire.limits import DecodeError

MB = 1 << 20


@pytest.mark.parametrize("arr", [np.arange(7, dtype=np.float64), np.ones((5, 7), np.float32),
                                 np.arange(6, dtype=np.int16).reshape(2, 3), np.asfortranarray(np.ones((3, 2)))])
def test_round_trips_with_the_real_package(arr) -> None:
    np.testing.assert_array_equal(json_numpy.loads(dumps_array(arr)), arr)
    np.testing.assert_array_equal(loads_action(json_numpy.dumps(arr).encode(), max_bytes=MB), arr)


def test_maps_and_the_double_encoded_form() -> None:
    a = np.arange(7, dtype=np.float64)
    assert loads_action(json_numpy.dumps({"action": a}).encode(), max_bytes=MB).shape == (7,)
    assert loads_action(json_numpy.dumps({"actions": a[None]}).encode(), max_bytes=MB).shape == (1, 7)
    double = json.dumps(json_numpy.dumps(a)).encode()  # deploy.py: JSONResponse(json_numpy.dumps(action))
    np.testing.assert_array_equal(loads_action(double, max_bytes=MB), a)


@pytest.mark.parametrize(("body", "why"), [
    (b'"error"', "no numeric action array"),
    (b"not json", "not JSON"),
    (b'{"__numpy__": "AAAA", "dtype": "|O", "shape": [1]}', "unsupported dtype"),
    (b'{"__numpy__": "AAAA", "dtype": "<f8", "shape": [7]}', "do not match"),
    (b'{"__numpy__": "!!", "dtype": "<f8", "shape": [1]}', "base64"),
    (b'{"__numpy__": "AAAA", "dtype": "<f8", "shape": [-1]}', "invalid dtype or shape"),
    (b'{"__numpy__": "AAAA", "dtype": "no such", "shape": [1]}', "dtype"),
    (b"[" * 100_000 + b"]" * 100_000, "not JSON"),
    (b" " * (MB + 1), "too large"),
])
def test_hostile_answers_are_decode_errors(body, why) -> None:
    with pytest.raises(DecodeError, match=why):
        loads_action(body, max_bytes=MB)
