"""Validating a robot's msgpack-numpy frame without decoding it: ``scan_steps(data, limits, keys)``.

The proxy forwards a robot's observation bytes verbatim; it needs only a verdict (would
``msgpack_decode.unpackb`` accept this frame?) and the few top-level values the session reads
(``reset``, the contract's ``state_key``). ``scan_steps`` walks the msgpack structure and applies
every rule of the bounded decoder (``msgpack_numpy``'s docstring): frame size, one document with no
trailing bytes, no ext types, str keys or bin keys only, valid UTF-8, container lengths, the
containers / items / depth limits, and the exact ndarray / npgeneric map checks (keys, marker,
dtype whitelist, shape, data length, bool and unicode contents). bin payloads are skipped by their
length and never copied, so a 48 MB camera image costs one header; the work is O(items), and the
walk yields after every ``step_tokens`` values (and every few MB of contents checked) so that an
event loop serves others in between.

Invariant (tests/test_wire_scan.py checks it against the decoder on generated and adversarial
frames): ``scan_steps`` accepts a frame exactly when ``unpackb`` does, with the same limits; for an
accepted frame whose top level is a map it returns ``{key: unpackb's value}`` for the ``keys`` the
map has, else None. Frames of at most ``small_bytes`` are simply decoded by ``unpackb`` (in C that
is cheaper than walking them in Python), and so are frames of more than ``walk_tokens`` values, by
``decode_steps`` (floods of small items: the C decoder is faster than a walk).
"""

from __future__ import annotations

import struct
from collections.abc import Generator, Iterable
from typing import Any

from safecontract.wire.limits import GEN_KEY, ND_KEY, DecodeError, WireLimits
from safecontract.wire.msgpack_decode import (
    CHECKED_KINDS,
    STEP_BYTES,
    _check_input,
    _decode_generic,
    contents_steps,
    decode_steps,
    ndarray_fields,
    unpackb,
)

STEP_TOKENS = 4096  # values walked between yields (~2 ms of Python)
# A frame of more values than this is not an observation of a few arrays: the C decoder (stepped)
# decides it, faster than a walk in Python (a 3 MB flood of short strings: ~4x).
WALK_TOKENS = 4096
_CONTENT_STEP = 4 << 20  # bytes of bool / unicode contents checked between yields
_LONG = "a map, array, str or bin is longer than allowed"
_TRUNCATED = "malformed msgpack (truncated)"


class _Container:
    """A closed map (or an ndarray / npgeneric map: a leaf) as its parent sees it."""

    __slots__ = ()


_MAP = _Container()
_LEAF = _Container()
_NOKEY = object()

# Header byte -> (kind, argument). kinds: v value, m / a map / array of arg items, s str of arg bytes,
# M / A / S / B map / array / str / bin with a length field of arg bytes, i / u / f numbers, x rejected.
_INT_FORMATS = {1: ">b", 2: ">h", 4: ">i", 8: ">q"}
_UINT_FORMATS = {1: ">B", 2: ">H", 4: ">I", 8: ">Q"}
_SPECIAL: dict[int, tuple[str, Any]] = {
    0xC0: ("v", None), 0xC2: ("v", False), 0xC3: ("v", True),
    0xC4: ("B", 1), 0xC5: ("B", 2), 0xC6: ("B", 4),
    0xCA: ("f", ">f"), 0xCB: ("f", ">d"),
    0xCC: ("u", 1), 0xCD: ("u", 2), 0xCE: ("u", 4), 0xCF: ("u", 8),
    0xD0: ("i", 1), 0xD1: ("i", 2), 0xD2: ("i", 4), 0xD3: ("i", 8),
    0xD9: ("S", 1), 0xDA: ("S", 2), 0xDB: ("S", 4),
    0xDC: ("A", 2), 0xDD: ("A", 4), 0xDE: ("M", 2), 0xDF: ("M", 4),
}


def _header(b: int) -> tuple[str, Any]:
    if b <= 0x7F:
        return "v", b
    if b <= 0x8F:
        return "m", b & 0x0F
    if b <= 0x9F:
        return "a", b & 0x0F
    if b <= 0xBF:
        return "s", b & 0x1F
    if b >= 0xE0:
        return "v", b - 0x100
    return _SPECIAL.get(b, ("x", None))  # 0xC1 (never used) and the ext types


_HEADERS: tuple[tuple[str, Any], ...] = tuple(_header(b) for b in range(256))


class _Frame:
    """An open map or array: what is collected so far."""

    __slots__ = ("height", "is_map", "items", "key", "remaining", "start")

    def __init__(self, is_map: bool, length: int, start: int) -> None:
        self.is_map = is_map
        self.remaining = length
        self.items: Any = {} if is_map else []
        self.key: Any = _NOKEY
        self.height = 0  # the height of the tallest container child (a leaf: 0)
        self.start = start


class _TooManyTokens(Exception):
    """The walk gives the frame to the decoder (``WALK_TOKENS``)."""


def scan_steps(data: bytes | bytearray | memoryview, *, limits: WireLimits, keys: Iterable[str] = (),
               step_tokens: int = STEP_TOKENS, small_bytes: int = STEP_BYTES,
               walk_tokens: int = WALK_TOKENS) -> Generator[None, None, dict[str, Any] | None]:
    """Validate ``data`` as ``unpackb(data, limits=limits)`` would; a generator that yields between
    bounded steps. Its return value: ``{key: value}`` of the top-level map's ``keys`` (decoded as
    ``unpackb`` decodes them), or None when the document is valid but not a map. Raises DecodeError.
    """
    wanted = frozenset(keys)
    _check_input(data, limits)
    if len(data) <= small_bytes:
        return _pick(unpackb(data, limits=limits), wanted)
    buf = memoryview(data).cast("B")
    spans: dict[str, tuple[int, int]] = {}
    try:
        root_kind = yield from _walk(buf, limits, wanted, spans, step_tokens, walk_tokens)
    except _TooManyTokens:
        return _pick((yield from decode_steps(data, limits=limits)), wanted)
    if root_kind is not _MAP:
        return None
    out: dict[str, Any] = {}
    for key, (start, end) in spans.items():
        out[key] = yield from decode_steps(buf[start:end], limits=limits)
    return out


def _pick(value: Any, wanted: frozenset[str]) -> dict[str, Any] | None:
    if not isinstance(value, dict):
        return None
    return {k: value[k] for k in wanted if k in value}


def _walk(buf: memoryview, limits: WireLimits, wanted: frozenset[str], spans: dict[str, tuple[int, int]],
          step_tokens: int, walk_tokens: int) -> Generator[None, None, Any]:
    """The structure walk; returns the root's value as its parent would see it."""
    n = len(buf)
    max_array = min(limits.max_container_len, n)
    max_map = min(limits.max_container_len, n // 2)
    max_str, max_bin = limits.max_str_bytes, limits.max_frame_bytes
    # Deeper raw nesting is never valid: below the depth limit only ndarray maps and their shape
    # lists (of ints) can nest, which adds 2 levels (and msgpack's own stack stops at 1024).
    max_raw_depth = min(limits.max_depth + 2, 1000)
    counts = [0, 0]  # containers, items
    stack: list[_Frame] = []
    unpack_from = struct.unpack_from
    headers = _HEADERS
    pos = 0
    budget = step_tokens
    tokens_left = walk_tokens
    while True:
        budget -= 1
        tokens_left -= 1
        if tokens_left < 0:
            raise _TooManyTokens
        if budget <= 0:
            budget = step_tokens
            yield
        if pos >= n:
            raise DecodeError(_TRUNCATED)
        start = pos
        kind, arg = headers[buf[pos]]
        pos += 1
        if kind == "v":
            value: Any = arg
            height = 0
        elif kind in "mMaA":
            if kind in "MA":
                if pos + arg > n:
                    raise DecodeError(_TRUNCATED)
                length = unpack_from(">H" if arg == 2 else ">I", buf, pos)[0]
                pos += arg
            else:
                length = arg
            is_map = kind in "mM"
            if length > (max_map if is_map else max_array):
                raise DecodeError(_LONG)
            if len(stack) + 1 > max_raw_depth:
                raise DecodeError("frame nested too deeply")
            frame = _Frame(is_map, length, start)
            if length:
                stack.append(frame)
                continue
            value, height = yield from _close(frame, limits, counts)
        elif kind in "sSB":
            if kind != "s":
                if pos + arg > n:
                    raise DecodeError(_TRUNCATED)
                length = unpack_from(_UINT_FORMATS[arg], buf, pos)[0]
                pos += arg
            else:
                length = arg
            if length > (max_bin if kind == "B" else max_str):
                raise DecodeError(_LONG)
            if pos + length > n:
                raise DecodeError(_TRUNCATED)
            if kind == "B":
                value = buf[pos:pos + length]  # a view: never copied
            else:
                try:
                    value = str(buf[pos:pos + length], "utf-8")
                except UnicodeDecodeError:
                    raise DecodeError("malformed msgpack (UnicodeDecodeError)") from None
                budget -= length >> 12
            pos += length
            height = 0
        elif kind in "iuf":
            if kind == "f":
                fmt, size = arg, (4 if arg == ">f" else 8)
            else:
                fmt, size = (_INT_FORMATS if kind == "i" else _UINT_FORMATS)[arg], arg
            if pos + size > n:
                raise DecodeError(_TRUNCATED)
            value = unpack_from(fmt, buf, pos)[0]
            pos += size
            height = 0
        else:
            raise DecodeError("msgpack ext types (and byte 0xc1) are not accepted")
        # Hand the value to its container; close every container it completes.
        while True:
            if not stack:
                if pos != n:
                    raise DecodeError("trailing bytes after the msgpack document")
                if height > limits.max_depth:
                    raise DecodeError("frame nested too deeply")
                return value
            top = stack[-1]
            if top.is_map:
                if top.key is _NOKEY:
                    if isinstance(value, memoryview):
                        value = bytes(value)
                    elif not isinstance(value, str):
                        raise DecodeError("malformed msgpack (ValueError)")  # strict_map_key
                    top.key = value
                    break
                top.items[top.key] = value
                if len(stack) == 1 and top.key in wanted:
                    spans[top.key] = (start, pos)
                top.key = _NOKEY
            else:
                top.items.append(value)
            if height > top.height:
                top.height = height
            top.remaining -= 1
            if top.remaining:
                break
            stack.pop()
            start = top.start
            value, height = yield from _close(top, limits, counts)


def _close(frame: _Frame, limits: WireLimits, counts: list[int]) -> Generator[None, None, tuple[Any, int]]:
    """Count a completed container and check it as the decoder's hooks do: (its value, its height)."""
    items = frame.items
    counts[0] += 1
    counts[1] += len(items)
    if counts[0] > limits.max_containers:
        raise DecodeError("too many maps and arrays in the frame")
    if counts[1] > limits.max_items:
        raise DecodeError("too many items in the frame")
    if not frame.is_map:
        return items, frame.height + 1
    if ND_KEY in items:
        # The decoder's checks, on a view of the data (never copied); contents in bounded slices.
        data, dtype, _ = ndarray_fields(items, limits, memoryview)
        if data and dtype.kind in CHECKED_KINDS:
            yield from contents_steps(data, dtype, _CONTENT_STEP)
        return _LEAF, 0
    if GEN_KEY in items:
        _check_generic(items, limits)
        return _LEAF, 0
    return _MAP, frame.height + 1


def _check_generic(obj: dict, limits: WireLimits) -> None:
    """``msgpack_decode._decode_generic``'s checks (a bin value is at most a few kB when valid)."""
    value = obj.get(b"data")
    if isinstance(value, memoryview):
        if len(value) > limits.max_str_itemsize:  # longer than any S<n> the limits allow
            raise DecodeError("npgeneric data does not match its dtype")
        obj = {**obj, b"data": bytes(value)}
    _decode_generic(obj, limits)
