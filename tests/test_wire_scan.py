"""``wire.scan_steps`` (the proxy's check of a robot frame it forwards verbatim) against the decoder.

The reference is ``unpackb``: the scan must accept exactly the frames it accepts, and return the
same top-level values for the keys asked for. Checked on the decoder fuzz's frame classes
(tests/test_reliability_decoder.py, adversarial ones included), property-based documents and
mutations, and the issue's expensive frames at full size (bounded steps). ``small_bytes=0`` and a
huge ``walk_tokens`` force the walk (the proxy decodes frames of at most 128 KiB, and floods of
more than 4096 values, with the decoder itself).
"""

from __future__ import annotations

import random
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
