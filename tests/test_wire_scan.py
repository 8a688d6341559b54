"""``wire.scan_steps`` (the proxy's check of a robot frame it forwards verbatim) against the decoder.

The reference is ``unpackb``: the scan must accept exactly the frames it accepts, and return the
same top-level values for the keys asked for. Checked on the decoder fuzz's frame classes
(tests/test_reliability_decoder.py, adversarial ones included), property-based documents and
mutations, each check of an ndarray map on its own (one reason on both sides), and the issue's
expensive frames at full size (bounded steps). ``small_bytes=0`` and a
huge ``walk_tokens`` force the walk (the proxy decodes frames of at most 128 KiB, and floods of
more than 4096 values, with the decoder itself).
"""

from __future__ import annotations

import random
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safecontract.wire import msgpack_scan
from safecontract.wire.msgpack_numpy import DEFAULT_LIMITS, DecodeError, WireLimits, packb, scan_steps, unpackb

sys.path.insert(0, str(Path(__file__).parent))
from reliability_kit import adversarial_frames
from test_reliability_decoder import CLASSES, PROPS, _documents

KEYS = ("reset", "state", "a", "doc", "x")
STEP_LIMIT_S = 0.050


def _drive(steps) -> tuple[object, int]:
    n = 0
    while True:
        try:
            next(steps)
            n += 1
        except StopIteration as done:
            return done.value, n


def _reference(frame: object, limits: WireLimits) -> tuple[str, object]:
    try:
        value = unpackb(frame, limits=limits)  # type: ignore[arg-type]
    except DecodeError:
        return "error", None
    if not isinstance(value, dict):
        return "ok", None
    return "ok", packb({k: value[k] for k in KEYS if k in value})  # KEYS order on both sides


def _scanned(frame: object, limits: WireLimits, step_tokens: int = 64,
             walk_tokens: int = 1 << 40) -> tuple[str, object]:
    try:
        value, _ = _drive(scan_steps(frame, limits=limits, keys=KEYS, small_bytes=0,  # type: ignore[arg-type]
                                     step_tokens=step_tokens, walk_tokens=walk_tokens))
    except DecodeError as exc:
        reason = exc.reason
    else:
        return "ok", None if value is None else packb({k: value[k] for k in KEYS if k in value})
    assert reason and len(reason) < 120  # short and peer-safe
    return "error", None


SMALL = WireLimits(max_depth=6, max_container_len=64, max_containers=40, max_items=300, max_str_bytes=64,
                   max_elements=4096, max_str_itemsize=8, max_frame_bytes=1 << 16)


@pytest.mark.parametrize("limits", [DEFAULT_LIMITS, SMALL], ids=["default limits", "small limits"])
def test_scan_agrees_with_the_decoder_on_every_fuzz_class(limits: WireLimits) -> None:
    rng = random.Random(13)
    seen: dict[str, set[str]] = {}
    for _round in range(6):
        for name, make in CLASSES.items():
            frame = make(rng)
            ref = _reference(frame, limits)
            got = _scanned(frame, limits, step_tokens=rng.choice([1, 7, 4096]))  # always the walk
            assert got == ref, (name, ref, got)
            assert _scanned(frame, limits, walk_tokens=rng.choice([0, 16, 4096])) == ref, name  # or the decoder
            seen.setdefault(name, set()).add(ref[0])
    assert set(seen) == set(CLASSES)
    assert seen["valid observation or document"] == {"ok"}


def test_scan_returns_the_decoded_top_level_values() -> None:
    state = np.arange(7, dtype=np.float32)
    image = np.zeros((480, 640, 3), np.uint8)
    frame = packb({"image": image, "state": state, "reset": True, "prompt": "x", "nested": {"state": 1}})
    value, _ = _drive(scan_steps(frame, limits=DEFAULT_LIMITS, keys=("state", "reset", "missing")))
    assert set(value) == {"state", "reset"} and value["reset"] is True
    np.testing.assert_array_equal(value["state"], state)
    assert value["state"].dtype == state.dtype
    assert _drive(scan_steps(packb([1, 2]), limits=DEFAULT_LIMITS, keys=("a",), small_bytes=0))[0] is None


@settings(PROPS, max_examples=150)
@given(_documents(), st.sampled_from([1, 3, 4096]))
def test_property_scan_accepts_what_the_decoder_accepts(doc: object, step: int) -> None:
    for frame in (packb({"doc": doc}), packb(doc)):
        assert _scanned(frame, DEFAULT_LIMITS, step) == _reference(frame, DEFAULT_LIMITS)
        assert _scanned(frame, SMALL, step) == _reference(frame, SMALL)


@PROPS
@given(_documents(), st.data())
def test_property_mutated_frames_scan_as_they_decode(doc: object, data: st.DataObject) -> None:
    frame = bytearray(packb({"doc": doc, "state": np.ones(3, np.float64)}))
    for _ in range(data.draw(st.integers(1, 4))):
        frame[data.draw(st.integers(0, len(frame) - 1))] = data.draw(st.integers(0, 255))
    frame = bytes(frame[: data.draw(st.integers(0, len(frame)))])
    assert _scanned(frame, DEFAULT_LIMITS) == _reference(frame, DEFAULT_LIMITS)


@pytest.mark.slow  # ~2.5 s: builds the 3 MB frames
def test_adversarial_frames_scan_in_bounded_steps() -> None:
    for name, frame in adversarial_frames().items():
        best_worst = float("inf")
        for _ in range(3):  # the machine is shared: the least disturbed of up to three runs
            if best_worst < STEP_LIMIT_S:
                break
            steps, worst = scan_steps(frame, limits=DEFAULT_LIMITS, keys=KEYS), 0.0
            while True:
                t0 = time.perf_counter()
                try:
                    next(steps)
                except StopIteration:
                    outcome = "accepted"
                    break
                except DecodeError as exc:
                    outcome = exc.reason
                    break
                finally:
                    worst = max(worst, time.perf_counter() - t0)
            best_worst = min(best_worst, worst)
        print(f"RELIABILITY scan of adversarial frame {name!r} ({len(frame) / 1e6:.1f} MB): "
              f"worst step {best_worst * 1e3:.1f} ms -> {outcome}")
        assert outcome != "accepted", name
        assert best_worst < STEP_LIMIT_S, name


def test_a_large_valid_frame_is_one_header_per_array() -> None:
    big = WireLimits(max_frame_bytes=1 << 27, max_elements=1 << 27)
    frame = packb({"image": np.zeros((4000, 4000, 3), np.uint8), "state": np.ones(14), "mask": np.ones(1 << 22, bool)})
    t0 = time.perf_counter()
    value, _ = _drive(scan_steps(frame, limits=big, keys=("state",)))
    elapsed = time.perf_counter() - t0
    print(f"RELIABILITY scan of a valid {len(frame) / 1e6:.0f} MB frame: {elapsed * 1e3:.1f} ms")
    assert value["state"].shape == (14,)
    mask = np.ones(1 << 22, bool)
    mask.view(np.uint8)[-1] = 2  # one bool byte that is not 0/1, at the end of the mask
    with pytest.raises(DecodeError, match="bool"):
        _drive(scan_steps(packb({"image": np.zeros(1 << 20, np.uint8), "mask": mask}), limits=big, keys=()))


def _ndarray_map(**fields: object) -> dict:
    base: dict = {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "<f4", b"shape": [2]}
    for key, value in fields.items():
        if value is _DROP:
            base.pop(key.encode())
        else:
            base[key.encode()] = value
    return base


_DROP = object()
_STRICT = WireLimits(allow_strings=False)
# One map per check of an ndarray map, each with the reason both sides must give (None: accepted).
_NDARRAY_CASES: list[tuple[str, dict, WireLimits, str | None]] = [
    ("valid", _ndarray_map(), DEFAULT_LIMITS, None),
    ("0-d", _ndarray_map(data=b"\x00" * 4, shape=[]), DEFAULT_LIMITS, None),
    ("empty bool", _ndarray_map(data=b"", dtype="|b1", shape=[0, 3]), DEFAULT_LIMITS, None),
    ("valid bool", _ndarray_map(data=b"\x00\x01", dtype="|b1"), DEFAULT_LIMITS, None),
    ("valid unicode", _ndarray_map(data="aé€😀".encode("utf-32-le"), dtype="<U2"), DEFAULT_LIMITS, None),
    ("extra key", {**_ndarray_map(), b"extra": 1}, DEFAULT_LIMITS, "exactly __ndarray__"),
    ("missing key", _ndarray_map(shape=_DROP), DEFAULT_LIMITS, "exactly __ndarray__"),
    ("marker 1", _ndarray_map(__ndarray__=1), DEFAULT_LIMITS, "marker must be true"),
    ("data str", _ndarray_map(data="\x00" * 8), DEFAULT_LIMITS, "data must be msgpack bin"),
    ("dtype bin", _ndarray_map(dtype=b"<f4"), DEFAULT_LIMITS, "dtype must be a msgpack str"),
    ("dtype object", _ndarray_map(dtype="|O"), DEFAULT_LIMITS, "unsupported dtype"),
    ("strings off", _ndarray_map(dtype="<U1"), _STRICT, "string arrays are not accepted"),
    ("string too wide", _ndarray_map(dtype="<U5000"), DEFAULT_LIMITS, "string dtype too wide"),
    ("shape int", _ndarray_map(shape=2), DEFAULT_LIMITS, "shape must be an array of ints"),
    ("rank 9", _ndarray_map(shape=[1] * 9), DEFAULT_LIMITS, "rank too large"),
    ("negative dim", _ndarray_map(shape=[-2]), DEFAULT_LIMITS, "non-negative ints"),
    ("bool dim", _ndarray_map(shape=[True, 2]), DEFAULT_LIMITS, "non-negative ints"),
    ("float dim", _ndarray_map(shape=[2.0]), DEFAULT_LIMITS, "non-negative ints"),
    ("huge dim", _ndarray_map(shape=[(1 << 26) + 1, 0]), DEFAULT_LIMITS, "dimension too large"),
    ("too many elements", _ndarray_map(shape=[8193, 8192]), DEFAULT_LIMITS, "too many elements"),
    ("short data", _ndarray_map(shape=[3]), DEFAULT_LIMITS, "data length does not match"),
    ("bool byte 2", _ndarray_map(data=b"\x00\x02", dtype="|b1"), DEFAULT_LIMITS, "bytes other than 0/1"),
    ("surrogate", _ndarray_map(data=b"\x00\xd8\x00\x00", dtype="<U1", shape=[1]), DEFAULT_LIMITS, "code points"),
    ("past U+10FFFF", _ndarray_map(data=b"\x00\x00\x11\x00", dtype="<U1", shape=[1]), DEFAULT_LIMITS, "code points"),
    ("big-endian surrogate", _ndarray_map(data=b"\x00\x00\xd8\x00", dtype=">U1", shape=[1]), DEFAULT_LIMITS,
     "code points"),
]


@pytest.mark.parametrize(("name", "ndarray", "limits", "reason"), _NDARRAY_CASES, ids=[c[0] for c in _NDARRAY_CASES])
def test_every_ndarray_check_gives_the_decoder_and_the_scan_the_same_verdict(
        name: str, ndarray: dict, limits: WireLimits, reason: str | None) -> None:
    frame = msgpack.packb({"x": ndarray, "state": ndarray}, use_bin_type=True)
    verdicts = []
    for check in (lambda: unpackb(frame, limits=limits),
                  lambda: _drive(scan_steps(frame, limits=limits, keys=("state",), small_bytes=0))):
        try:
            check()
        except DecodeError as exc:
            verdicts.append(exc.reason)
        else:
            verdicts.append(None)
    assert verdicts[0] == verdicts[1], name
    if reason is None:
        assert verdicts[0] is None, name
    else:
        assert verdicts[0] is not None and reason in verdicts[0], (name, verdicts[0])


@pytest.mark.parametrize("dtype", [np.bool_, np.dtype("<U3"), np.dtype(">U3")], ids=["bool", "<U", ">U"])
def test_contents_are_checked_in_slices_up_to_the_last_element(monkeypatch: pytest.MonkeyPatch,
                                                                 dtype: np.dtype) -> None:
    monkeypatch.setattr(msgpack_scan, "_CONTENT_STEP", 64)  # bytes per slice: 1 kB of contents is 16+ slices
    good = np.zeros(1000, dtype) if dtype == np.bool_ else np.full(250, "ab€", dtype)
    value, steps = _drive(scan_steps(packb({"a": good}), limits=DEFAULT_LIMITS, keys=("a",), small_bytes=0))
    np.testing.assert_array_equal(value["a"], good)
    assert steps >= good.nbytes // 64 - 1  # a yield between slices
    bad = good.copy()
    raw = bad.view(np.uint8)
    if dtype == np.bool_:
        raw[-1] = 2
    else:  # the last code point of the last element: a surrogate, in the array's byte order
        raw[-4:] = np.frombuffer(np.array([0xDFFF], dtype.byteorder.replace("=", "<") + "u4").tobytes(), np.uint8)
    frame = packb({"a": bad})
    with pytest.raises(DecodeError) as scanned:
        _drive(scan_steps(frame, limits=DEFAULT_LIMITS, keys=(), small_bytes=0))
    with pytest.raises(DecodeError) as decoded:
        unpackb(frame)
    assert scanned.value.reason == decoded.value.reason
