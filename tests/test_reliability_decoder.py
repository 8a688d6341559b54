"""Decoder fuzz: the bounded msgpack-numpy decoder never crashes, never hangs, and yields in steps.

- ``test_generated_frames``: at least 20,000 frames of 24 classes (random bytes, valid observations,
  truncations, bit flips, ext types, bad ndarray maps, length-header bombs, floods of maps, lists,
  ints and strings, nested scalars, deep nesting, ...), each decoded twice: by ``unpackb`` and by
  ``decode_steps`` with small random steps (so every chunk boundary of the stepped decoder is
  crossed). Both must agree (the same value, or both a DecodeError); any other exception is a crash.
- ``test_property_*``: the same agreement, property-based (hypothesis documents and mutations).
- ``test_adversarial_frames_decode_in_bounded_steps``: the issue's expensive frames at full size
  (2.9 MB of empty maps, ...): refused, and no single decode step takes more than 50 ms.

Figures are printed with the prefix ``RELIABILITY`` (run with ``-s`` to see them).
"""

from __future__ import annotations

import random
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safecontract.wire.msgpack_numpy import (
    DEFAULT_LIMITS,
    STEP_BYTES,
    DecodeError,
    WireLimits,
    decode_steps,
    packb,
    unpackb,
)

sys.path.insert(0, str(Path(__file__).parent))
from reliability_kit import adversarial_frames

N_FRAMES = 20_000
STEP_LIMIT_S = 0.050  # the bound on disturbing another robot
_ND = b"__ndarray__"


# --------------------------------------------------------------------------------------- frame classes


def _arr(data: bytes, dtype: str, shape: object, **extra: object) -> dict:
    return {_ND: True, b"data": data, b"dtype": dtype, b"shape": shape, **extra}


def _pack(value: object) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def _array_header(n: int) -> bytes:
    return b"\xdc" + struct.pack(">H", n) if n < 1 << 16 else b"\xdd" + struct.pack(">I", n)


def _flood(item: bytes, total: int, per_list: int = 4000) -> bytes:
    """{"a": [[item]*per_list, ...]} with ``total`` items, built as bytes (no Python lists)."""
    lists, rest = divmod(total, per_list)
    inner = (_array_header(per_list) + item * per_list) * lists + (_array_header(rest) + item * rest if rest else b"")
    return b"\x81\xa1a" + _array_header(lists + (1 if rest else 0)) + inner


def _count(rng: random.Random, typical: int, limit: int) -> int:
    """Mostly ``typical``-sized; one in eight just over ``limit`` (where the decoder must stop)."""
    return rng.randint(limit + 1, limit + limit // 8) if rng.random() < 0.125 else rng.randint(1, typical)


def _wide_maps(rng: random.Random) -> bytes:
    """{"a": [map of n str keys] * m} as bytes: the keys cost a str each, the values nothing."""
    n = rng.randint(16, 4096)
    one = b"\xde" + struct.pack(">H", n) + b"".join(_KEYS[:n])
    return b"\x81\xa1a" + _array_header(m := _count(rng, 8, 300_000 // n)) + one * m


_KEYS = [msgpack.packb(f"k{i}") + b"\x00" for i in range(4096)]


def _nested_scalars(levels: int, per_level: int) -> bytes:
    """``levels`` nested lists of ``per_level`` ints each (none closes before the innermost)."""
    return b"\x81\xa1a" + (_array_header(per_level + 1) + b"\x00" * per_level) * levels + b"\x90"


def _observation(rng: random.Random) -> dict:
    d = rng.randint(1, 14)
    obs: dict = {"state": np.asarray([rng.uniform(-1, 1) for _ in range(d)], np.float32), "prompt": "pick it up"}
    if rng.random() < 0.5:
        h = rng.randint(1, 16)
        obs["images"] = {"cam": np.zeros((h, h, 3), np.uint8), "wrist": np.ones((h, 2), np.float16)}
    if rng.random() < 0.3:
        obs["reset"] = rng.random() < 0.5
        obs["extra"] = [rng.randint(-5, 5) for _ in range(rng.randint(0, 8))]
    return obs


def _document(rng: random.Random, depth: int = 0) -> object:
    r = rng.random()
    if depth > 3 or r < 0.4:
        return rng.choice([None, True, 1, -7, 2**40, 0.5, "x" * rng.randint(0, 5), b"\x00\x01",
                           np.int16(3), np.float32(1.5), np.arange(rng.randint(0, 6), dtype=np.int32)])
    if r < 0.7:
        return [_document(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {f"k{i}": _document(rng, depth + 1) for i in range(rng.randint(0, 4))}


def _valid(rng: random.Random) -> bytes:
    return packb(_observation(rng)) if rng.random() < 0.5 else packb({"doc": _document(rng)})


def _mutated(rng: random.Random) -> bytes:
    frame = bytearray(_valid(rng))
    for _ in range(rng.randint(1, 4)):
        frame[rng.randrange(len(frame))] = rng.randrange(256)
    return bytes(frame)


CLASSES: dict[str, Callable[[random.Random], bytes | str | bytearray | memoryview]] = {
    "random bytes": lambda r: r.randbytes(r.randint(0, 300)),
    "valid observation or document": _valid,
    "truncated valid frame": lambda r: (lambda f: f[: r.randrange(len(f))])(_valid(r)),
    "bit-flipped valid frame": _mutated,
    "trailing bytes": lambda r: _valid(r) + r.randbytes(r.randint(1, 8)),
    "ext types": lambda r: _pack({"a": msgpack.ExtType(r.randint(0, 127), r.randbytes(r.randint(0, 9)))})
    if r.random() < 0.7 else b"\x81\xa1a" + r.choice([b"\xd6\xff\x00\x00\x00\x00", b"\xc7\x00\x05", b"\xd4\x01\x00"]),
    "non-str map keys": lambda r: _pack({r.choice([1, 2.5, None, True]): 1})
    if r.random() < 0.7 else b"\x81\x91\x00\x00",
    "deep nesting": lambda r: b"\x81\xa1a" + r.choice([b"\x91", b"\x81\xa1b"]) * r.randint(30, 3000) + b"\xc0",
    "bad ndarray dtype": lambda r: _pack({"x": _arr(b"\x00" * 16, r.choice(
        ["|O", "<c16", "|V8", "<M8[s]", "<f16", "int", "", "<U0", "<U99999999", "S", "|b2", ">f3"]), [1])}),
    "ndarray data length mismatch": lambda r: _pack({"x": _arr(b"\x00" * r.randint(0, 40), "<f4", [r.randint(0, 9)])}),
    "bad ndarray shape": lambda r: _pack({"x": _arr(b"", "<f4", r.choice(
        [[-1], [True], [1 << 30, 1 << 30], [1] * 9, 4, "4", [0.5], None, [1 << 27, 0]]))}),
    "bad ndarray marker or keys": lambda r: _pack({"x": r.choice([
        {_ND: 1, b"data": b"", b"dtype": "<f4", b"shape": [0]}, _arr(b"", "<f4", [0], x=1),
        {_ND: True, b"data": b"", b"dtype": "<f4"}, _arr("text", "<f4", [1]), _arr(b"\x00" * 4, b"<f4", [1])])}),
    "invalid bool or unicode contents": lambda r: _pack({"x": r.choice([
        _arr(bytes([r.randint(2, 255)]), "|b1", [1]), _arr(b"\x00\xd8\x00\x00", "<U1", [1]),
        _arr(b"\xff\xff\xff\x7f", "<U1", [1])])}),
    "bad npgeneric": lambda r: _pack({"x": r.choice([
        {b"__npgeneric__": True, b"data": "s", b"dtype": "<i4"},
        {b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"},
        {b"__npgeneric__": True, b"data": 1, b"dtype": "<i4", b"shape": []},
        {b"__npgeneric__": 0, b"data": 1, b"dtype": "<i4"},
        {b"__npgeneric__": True, b"data": 1.5, b"dtype": "|b1"}])}),
    "length-header bomb": lambda r: b"\x81\xa1a" + r.choice([b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff",
                                                            b"\xdb\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                                                            b"\xdc\xff\xff"]) * r.randint(1, 1000),
    "flood of empty maps": lambda r: _flood(b"\x80", _count(r, 4000, DEFAULT_LIMITS.max_containers)),
    "flood of empty lists": lambda r: _flood(b"\x90", _count(r, 4000, DEFAULT_LIMITS.max_containers)),
    "flood of small ints": lambda r: _flood(b"\x00", _count(r, 20_000, DEFAULT_LIMITS.max_items)),
    "flood of short strings": lambda r: _flood(b"\xa1x", _count(r, 20_000, DEFAULT_LIMITS.max_items)),
    "over-long container": lambda r: _array_header(r.randint(4097, 70_000)) + b"\x00" * 70_000,
    "wide maps": _wide_maps,
    "nested scalars": lambda r: _nested_scalars(r.randint(10, 1000), r.randint(10, 400)),
    "invalid UTF-8": lambda r: b"\x81\xa1a\xa2" + r.choice([b"\xff\xfe", b"\xc3\x28", b"\xed\xa0"]),
    "text or odd input types": lambda r: r.choice(["text frame", bytearray(_valid(r)), memoryview(_valid(r)), b""]),
}


# --------------------------------------------------------------------------------------- decoding both ways


def _outcome(frame: object, step_bytes: int | None = None) -> tuple[str, object]:
    """("ok", re-encoded value) or ("error", reason); any other exception propagates (a crash)."""
    try:
        if step_bytes is None:
            value = unpackb(frame)  # type: ignore[arg-type]
        else:
            steps = decode_steps(frame, step_bytes=step_bytes)  # type: ignore[arg-type]
            while True:
                try:
                    next(steps)
                except StopIteration as done:
                    value = done.value
                    break
    except DecodeError as exc:
        reason = exc.reason
    else:
        return "ok", packb(value)
    assert reason and len(reason) < 120  # short and peer-safe
    return "error", reason


# The costly classes (thousands of items per frame) come once every HEAVY_EVERY rounds.
HEAVY = frozenset({"flood of empty maps", "flood of empty lists", "flood of small ints", "flood of short strings",
                   "wide maps", "nested scalars", "deep nesting"})
HEAVY_EVERY = 4


def _schedule(n: int) -> list[str]:
    out: list[str] = []
    rounds = 0
    while len(out) < n:
        out += [c for c in CLASSES if c not in HEAVY or rounds % HEAVY_EVERY == 0]
        rounds += 1
    return out[:n]


@pytest.mark.slow  # ~15 s on the project's 2-core machine
def test_generated_frames() -> None:
    rng = random.Random(14)
    schedule = _schedule(N_FRAMES)
    names = list(CLASSES)
    outcomes: Counter[tuple[str, str]] = Counter()
    worst: tuple[float, str] = (0.0, "")
    t_all = time.perf_counter()
    for name in schedule:
        frame = CLASSES[name](rng)
        t0 = time.perf_counter()
        whole = _outcome(frame)
        worst = max(worst, (time.perf_counter() - t0, name))
        # Tiny steps cross every byte boundary of small frames; large frames get realistic steps.
        step = rng.choice([1, 7, 64] if len(frame) < 4096 else [4096, 65_536, STEP_BYTES])
        stepped = _outcome(frame, step_bytes=step)
        assert whole[0] == stepped[0], (name, whole, stepped)
        if whole[0] == "ok":
            assert whole[1] == stepped[1], name
        outcomes[(name, whole[0])] += 1
    elapsed = time.perf_counter() - t_all
    ok = sum(n for (_, kind), n in outcomes.items() if kind == "ok")
    print(f"RELIABILITY decoder fuzz: {N_FRAMES} frames of {len(names)} classes, decoded twice each in "
          f"{elapsed:.1f} s: 0 crashes, {ok} valid, {N_FRAMES - ok} refused with DecodeError; "
          f"slowest one-call unpackb {worst[0] * 1e3:.1f} ms ({worst[1]}; the proxy decodes in steps)")
    assert elapsed < 120, "the fuzz must run in bounded time"
    assert {name for name, _ in outcomes} == set(names)  # every class ran
    assert outcomes[("valid observation or document", "ok")] == schedule.count("valid observation or document")
    for flood in ("flood of empty maps", "flood of small ints"):  # both sides of the limits were hit
        assert outcomes[(flood, "ok")] > 0 and outcomes[(flood, "error")] > 0


# --------------------------------------------------------------------------------------- property-based


def _documents() -> st.SearchStrategy:
    leaves = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=False),
                       st.text(max_size=8), st.binary(max_size=8),
                       st.integers(0, 5).map(lambda n: np.arange(n, dtype=np.float32)))
    return st.recursive(leaves, lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=4), c,
                                                                                              max_size=4)),
                        max_leaves=20)


PROPS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@PROPS
@given(_documents(), st.sampled_from([1, 3, 16, 256]))
def test_property_stepped_decoding_equals_whole(doc: object, step: int) -> None:
    frame = packb({"obs": doc})
    assert _outcome(frame) == _outcome(frame, step_bytes=step) == ("ok", frame)


@PROPS
@given(_documents(), st.data())
def test_property_mutated_frames_agree_and_never_crash(doc: object, data: st.DataObject) -> None:
    frame = bytearray(packb({"obs": doc}))
    for _ in range(data.draw(st.integers(1, 4))):
        frame[data.draw(st.integers(0, len(frame) - 1))] = data.draw(st.integers(0, 255))
    frame = frame[: data.draw(st.integers(0, len(frame)))]
    whole, stepped = _outcome(bytes(frame)), _outcome(bytes(frame), step_bytes=data.draw(st.sampled_from([1, 5, 64])))
    assert whole[0] == stepped[0]
    if whole[0] == "ok":
        assert whole[1] == stepped[1]


# --------------------------------------------------------------------------------------- bounded steps


def test_adversarial_frames_decode_in_bounded_steps() -> None:
    rows = []
    for name, frame in adversarial_frames().items():
        best_worst = float("inf")
        for _ in range(3):  # the machine is shared: take the least disturbed of three runs
            steps, worst, n = decode_steps(frame), 0.0, 0
            while True:
                t0 = time.perf_counter()
                try:
                    next(steps)
                except StopIteration:
                    outcome = "decoded"
                    break
                except DecodeError as exc:
                    outcome = exc.reason
                    break
                finally:
                    worst = max(worst, time.perf_counter() - t0)
                    n += 1
            best_worst = min(best_worst, worst)
        rows.append((name, len(frame), n, best_worst, outcome))
        assert outcome != "decoded", name  # every one of them exceeds a limit
    for name, size, n, worst, outcome in rows:
        print(f"RELIABILITY adversarial frame {name!r} ({size / 1e6:.1f} MB): {n} steps, "
              f"worst step {worst * 1e3:.1f} ms -> {outcome}")
    assert max(r[3] for r in rows) <= STEP_LIMIT_S, rows
    # The frame, decoded in one call with the default limits, is refused at once.
    frame = adversarial_frames()["2.9 MB of empty maps (issue)"]
    t0 = time.perf_counter()
    assert _outcome(frame)[0] == "error"
    assert time.perf_counter() - t0 < STEP_LIMIT_S
    assert DEFAULT_LIMITS.max_containers <= 1 << 14 and DEFAULT_LIMITS.max_items <= 1 << 18


def _reason(frame: object, **kw: object) -> str:
    with pytest.raises(DecodeError) as err:
        unpackb(frame, **kw)  # type: ignore[arg-type]
    return err.value.reason


# --------------------------------------------------------------------------------------- the limits themselves


def _drive(steps) -> tuple[object, int]:
    n = 0
    while True:
        try:
            next(steps)
            n += 1
        except StopIteration as done:
            return done.value, n


def test_total_containers_and_items_are_bounded_while_decoding() -> None:
    limits = WireLimits(max_containers=10, max_items=50)
    assert unpackb(packb([[i] for i in range(9)]), limits=limits) == [[i] for i in range(9)]  # 10 containers
    assert "too many maps and arrays" in _reason(packb([[i] for i in range(10)]), limits=limits)
    assert "too many items" in _reason(packb([list(range(30)), list(range(30))]), limits=limits)
    # The frame: 2.9 MB of empty maps. Refused by the per-container limit before any map is built,
    # and, split into short lists, by the container count after max_containers maps, not 2.88 M.
    assert "longer than allowed" in _reason(msgpack.packb({"a": [[{}] * 65_535] * 44}))
    assert "too many maps and arrays" in _reason(msgpack.packb({"a": [[{}] * 4000] * 720}))
    # An ndarray map counts as one container with four items: a normal observation is far from the bounds.
    obs = {"images": {f"cam{i}": np.zeros((4, 4, 3), np.uint8) for i in range(8)}, "state": np.zeros(14, np.float32)}
    assert packb(unpackb(packb(obs))) == packb(obs)


def test_declared_lengths_cannot_exceed_the_frame() -> None:
    # 3 kB of nested "array of 65535" headers: msgpack would allocate every declared list up front.
    assert "longer than allowed" in _reason(b"\xdc\xff\xff" * 1000 + b"\x00" * 62_000)
    assert "longer than allowed" in _reason(b"\x81\xa1a" + b"\xdd\xff\xff\xff\xff" * 1000)
    assert unpackb(packb([0] * 4096)) == [0] * 4096  # the default per-container limit itself is fine


@pytest.mark.parametrize("step", [1, 3, 64, 1 << 20])
def test_decode_steps_equals_unpackb(step: int) -> None:
    doc = {"state": np.arange(6, dtype=np.float32), "prompt": "x" * 300, "nested": [[1, 2], {"a": [3] * 50}]}
    frame = packb(doc)
    value, n = _drive(decode_steps(frame, step_bytes=step))
    assert packb(value) == packb(unpackb(frame)) == frame
    assert n == (0 if step >= len(frame) else -(-len(frame) // step) - 1)  # one yield between steps
    for bad in (frame + b"\x00", frame[:-1], b"\xc1" * 10):
        with pytest.raises(DecodeError):
            _drive(decode_steps(bad, step_bytes=step))
        with pytest.raises(DecodeError):
            unpackb(bad)


def test_decode_steps_bounds_each_step_of_a_large_frame() -> None:
    frame = msgpack.packb({"a": [[0] * 4000] * 100})  # 400 k ints > max_items, 400 kB
    steps = decode_steps(frame, step_bytes=64 * 1024)
    with pytest.raises(DecodeError, match="too many items"):
        _drive(steps)
    value, n = _drive(decode_steps(packb({"img": np.zeros(1 << 20, np.uint8)}), step_bytes=64 * 1024))
    assert value["img"].shape == (1 << 20,) and n == 16  # a 1 MiB image: 17 steps, 16 yields
