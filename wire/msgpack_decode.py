"""The validating, bounded decoder of openpi's msgpack-numpy frames (`unpackb`, `decode_steps`).

What it accepts and why is described in `safecontract.wire.msgpack_numpy` (the public module:
import these from there); the limits are `safecontract.wire.limits.WireLimits`.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from typing import Any

import msgpack
import numpy as np

from safecontract.wire.limits import (
    DEFAULT_LIMITS,
    GEN_KEY,
    GEN_KEYS,
    ND_KEY,
    ND_KEYS,
    NUMERIC_DTYPE_RE,
    STRING_DTYPE_RE,
    DecodeError,
    WireLimits,
)

# Parsed numeric dtypes by wire string; the whitelist is finite (4 byte-order chars x 12), so the
# cache is bounded. String dtypes are not cached (unbounded set) and depend on the limits.
_NUMERIC_DTYPES: dict[str, np.dtype] = {}


def _parse_dtype(value: Any, limits: WireLimits) -> np.dtype:
    if not isinstance(value, str):
        raise DecodeError("ndarray dtype must be a msgpack str")
    cached = _NUMERIC_DTYPES.get(value)
    if cached is not None:
        return cached
    if NUMERIC_DTYPE_RE.fullmatch(value):
        dtype = np.dtype(value)
        _NUMERIC_DTYPES[value] = dtype
        return dtype
    m = STRING_DTYPE_RE.fullmatch(value)
    if m is not None:
        if not limits.allow_strings:
            raise DecodeError("string arrays are not accepted")
        if int(m.group(2)) > limits.max_str_itemsize:
            raise DecodeError("string dtype too wide")
        return np.dtype(value)
    raise DecodeError("unsupported dtype (allowed: bool, int, uint, float16/32/64, S<n>, U<n>)")


def ndarray_fields(obj: dict, limits: WireLimits, bin_type: type) -> tuple[Any, np.dtype, list[int]]:
    """Check an ndarray map as openpi writes it; return its (data, dtype, shape), or raise DecodeError.

    The one copy of these checks: the decoder (``data`` is ``bytes``) and the scanner
    (``msgpack_scan``, ``data`` is a ``memoryview`` of the frame: ``bin_type``) both call it, so they
    accept the same maps. On return ``len(data) == prod(shape) * dtype.itemsize`` exactly; the
    contents of bool and unicode arrays are checked by ``contents_steps``.
    """
    if obj.keys() != ND_KEYS:
        raise DecodeError("ndarray map must have exactly __ndarray__, data, dtype, shape")
    if obj[ND_KEY] is not True:
        raise DecodeError("ndarray marker must be true")
    data = obj[b"data"]
    if not isinstance(data, bin_type):
        raise DecodeError("ndarray data must be msgpack bin")
    dtype = _parse_dtype(obj[b"dtype"], limits)
    shape = obj[b"shape"]
    if not isinstance(shape, list):
        raise DecodeError("ndarray shape must be an array of ints")
    if len(shape) > limits.max_ndim:
        raise DecodeError("ndarray rank too large")
    count = 1
    for dim in shape:
        # bool is an int subclass; msgpack true/false is never a valid dimension.
        if type(dim) is not int or dim < 0:
            raise DecodeError("ndarray shape entries must be non-negative ints")
        if dim > limits.max_elements:
            raise DecodeError("ndarray dimension too large")
        count *= dim
    if count > limits.max_elements:
        raise DecodeError("ndarray has too many elements")
    if len(data) != count * dtype.itemsize:
        raise DecodeError("ndarray data length does not match shape and dtype")
    return data, dtype, shape


# dtype kinds with byte patterns that are not values (bool, unicode): `contents_steps` checks them.
CHECKED_KINDS = "bU"


def contents_steps(data: Any, dtype: np.dtype, step_bytes: int) -> Generator[None, None, None]:
    """Reject a bool array's bytes other than 0/1 and a unicode array's invalid code points.

    ``data`` is the array's buffer (``ndarray_fields``); at most ``step_bytes`` are checked between
    yields, so a 256 MiB bool array costs bounded steps (``step_bytes >= len(data)``: no yield).
    """
    if dtype.kind == "b":
        raw = np.frombuffer(data, dtype=np.uint8)
        check, problem = _bool_bytes_ok, "bool array holds bytes other than 0/1"
    else:
        order = ">" if dtype.byteorder == ">" else "<"
        raw = np.frombuffer(data, dtype=np.dtype(f"{order}u4"))
        check, problem = _code_points_ok, "unicode array holds invalid code points"
    step = max(1, step_bytes // raw.itemsize)
    for i in range(0, raw.size, step):
        if not check(raw[i:i + step]):
            raise DecodeError(problem)
        if i + step < raw.size:
            yield


def _bool_bytes_ok(part: np.ndarray) -> bool:
    return int(part.max()) <= 1


def _code_points_ok(part: np.ndarray) -> bool:
    return int(part.max()) <= 0x10FFFF and not np.any((part >= 0xD800) & (part <= 0xDFFF))


def _decode_ndarray(obj: dict, limits: WireLimits, copy: bool) -> np.ndarray:
    data, dtype, shape = ndarray_fields(obj, limits, bytes)
    arr = np.ndarray(shape=tuple(shape), dtype=dtype, buffer=data)
    if data and dtype.kind in CHECKED_KINDS:
        for _ in contents_steps(data, dtype, len(data)):
            pass
    return arr.copy() if copy else arr


def _decode_generic(obj: dict, limits: WireLimits) -> np.generic:
    if obj.keys() != GEN_KEYS:
        raise DecodeError("npgeneric map must have exactly __npgeneric__, data, dtype")
    if obj[GEN_KEY] is not True:
        raise DecodeError("npgeneric marker must be true")
    dtype = _parse_dtype(obj[b"dtype"], limits)
    value = obj[b"data"]
    kind = dtype.kind
    # openpi writes obj.item(): bool for b, int for i/u, float for f (int accepted: exact), str for
    # U, bytes for S. Check the type so numpy never coerces something surprising.
    if kind == "b":
        ok = type(value) is bool
    elif kind in "iu":
        ok = type(value) is int
    elif kind == "f":
        ok = type(value) in (float, int)
    elif kind == "U":
        ok = isinstance(value, str) and len(value) <= dtype.itemsize // 4
    else:  # "S"
        ok = isinstance(value, bytes) and len(value) <= dtype.itemsize
    if not ok:
        raise DecodeError("npgeneric data does not match its dtype")
    if kind in "iu":
        info = np.iinfo(dtype)
        if not info.min <= value <= info.max:
            raise DecodeError("npgeneric integer out of range for its dtype")
    try:
        # np.float16(1e300) -> inf with a RuntimeWarning only; that is what openpi gives too.
        with np.errstate(over="ignore"):
            return dtype.type(value)
    except (ValueError, OverflowError, TypeError) as exc:
        raise DecodeError("npgeneric data does not fit its dtype") from exc


def _make_hooks(limits: WireLimits, copy: bool):
    """Return (object_hook, list_hook, container_count) for one decode call.

    The hooks count containers and their entries and stop the decode (DecodeError) as soon as the
    frame has more than `max_containers` / `max_items`. A document with no more containers than
    `max_depth` cannot be nested too deeply, so the depth walk is skipped for ordinary frames.
    """
    count = [0, 0]  # containers, items
    max_containers, max_items = limits.max_containers, limits.max_items

    def tally(n: int) -> None:
        count[0] += 1
        count[1] += n
        if count[0] > max_containers:
            raise DecodeError("too many maps and arrays in the frame")
        if count[1] > max_items:
            raise DecodeError("too many items in the frame")

    def object_hook(obj: dict) -> Any:
        tally(len(obj))
        # Same dispatch as openpi: marker key presence decides. Called bottom-up, so nested values
        # are already decoded (a nested array under b"data" then fails the bytes check).
        if ND_KEY in obj:
            return _decode_ndarray(obj, limits, copy)
        if GEN_KEY in obj:
            return _decode_generic(obj, limits)
        return obj

    def list_hook(obj: list) -> list:
        tally(len(obj))
        return obj

    return object_hook, list_hook, count


def _ext_hook(code: int, data: bytes) -> Any:
    raise DecodeError("msgpack ext types are not accepted")


def _depth_steps(root: Any, max_depth: int, budget: int = 1 << 16) -> Iterator[None]:
    """Iterative walk: containers (dict, list) nested deeper than `max_depth` are rejected.

    Yields after about `budget` visited entries (the walk of a frame with `max_items` entries is
    split into a few bounded steps).
    """
    if not isinstance(root, (dict, list)):
        return
    stack: list[tuple[Any, int]] = [(root, 1)]
    visited = 0
    while stack:
        node, depth = stack.pop()
        if depth > max_depth:
            raise DecodeError("frame nested too deeply")
        children = node.values() if isinstance(node, dict) else node
        visited += len(children)
        for child in children:
            if isinstance(child, (dict, list)):
                stack.append((child, depth + 1))
        if visited >= budget:
            visited = 0
            yield


def _check_depth(root: Any, max_depth: int) -> None:
    for _ in _depth_steps(root, max_depth):
        pass


def _check_input(data: Any, limits: WireLimits) -> None:
    if isinstance(data, str):
        raise DecodeError("expected a binary frame, got text")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("expected bytes")
    if len(data) > limits.max_frame_bytes:
        raise DecodeError("frame too large")


def _unpack_options(limits: WireLimits, size: int) -> dict[str, Any]:
    # A declared length never exceeds what the frame can hold (1 byte per item, 2 per map entry):
    # msgpack allocates a container's declared length when it reads the header, so a 3 kB frame of
    # nested "65535-item" headers would otherwise allocate ~500 MB before failing.
    return {
        "ext_hook": _ext_hook,
        "raw": False,
        "strict_map_key": True,
        "use_list": True,
        "max_str_len": limits.max_str_bytes,
        "max_bin_len": limits.max_frame_bytes,
        "max_array_len": min(limits.max_container_len, size),
        "max_map_len": min(limits.max_container_len, size // 2),
        "max_ext_len": 0,
    }


def _as_decode_error(exc: BaseException) -> DecodeError:
    """msgpack's own errors as a DecodeError with a peer-safe reason (never the peer's data)."""
    if isinstance(exc, DecodeError):
        return exc
    if isinstance(exc, msgpack.exceptions.ExtraData):
        return DecodeError("trailing bytes after the msgpack document")
    if isinstance(exc, (msgpack.exceptions.StackError, RecursionError)):
        # RecursionError is defensive: msgpack's C stack limit should fire first.
        return DecodeError("frame nested too deeply")
    if isinstance(exc, ValueError) and "exceeds max_" in str(exc):
        return DecodeError("a map, array, str or bin is longer than allowed")
    # Truncated input, bad bytes, non-str map keys and invalid UTF-8 are ValueError/TypeError
    # subclasses whose text may quote peer data: keep only the class name.
    return DecodeError(f"malformed msgpack ({type(exc).__name__})")


_MSGPACK_ERRORS = (ValueError, TypeError, OverflowError, UnicodeDecodeError, RecursionError)


def unpackb(data: bytes | bytearray | memoryview, *, limits: WireLimits = DEFAULT_LIMITS,
            copy: bool = False) -> Any:
    """Decode one frame written by openpi's (or our) `packb`, validating everything.

    Returns the decoded value: maps with str/bin keys as dicts, msgpack arrays as lists, ndarrays
    as read-only zero-copy views (writable copies with `copy=True`), numpy scalars as np.generic.
    Raises DecodeError (a ValueError) with a short, peer-safe `reason` for any invalid frame.
    One call, no yields: use `decode_steps` where a large frame must not hold up other work.
    """
    _check_input(data, limits)
    object_hook, list_hook, count = _make_hooks(limits, copy)
    try:
        value = msgpack.unpackb(data, object_hook=object_hook, list_hook=list_hook,
                               **_unpack_options(limits, len(data)))
    except _MSGPACK_ERRORS as exc:  # DecodeError (a ValueError) from the hooks included
        raise _as_decode_error(exc) from exc
    if count[0] > limits.max_depth:
        _check_depth(value, limits.max_depth)
    return value


STEP_BYTES = 128 * 1024


def decode_steps(data: bytes | bytearray | memoryview, *, limits: WireLimits = DEFAULT_LIMITS,
                 copy: bool = False, step_bytes: int = STEP_BYTES) -> Generator[None, None, Any]:
    """`unpackb` as a generator: each step consumes at most `step_bytes` of input, then yields.

    Drive it with ``next()`` until StopIteration, whose ``value`` is the decoded frame; every
    error is the DecodeError `unpackb` raises (the reason for a truncated frame may differ). A
    frame of at most `step_bytes` is decoded in one step by `unpackb` itself (no extra copy).
    Larger frames are fed to a `msgpack.Unpacker`, which keeps its state between steps, so a
    step's cost is bounded by its bytes (about 128 K tiny items at most), not by the frame.
    """
    _check_input(data, limits)
    if len(data) <= step_bytes:
        return unpackb(data, limits=limits, copy=copy)
    object_hook, list_hook, count = _make_hooks(limits, copy)
    # read_size: the buffer is allocated once at the frame's size (lazily faulted in), so feeding it
    # never reallocates and copies what was fed so far (a large frame would otherwise be copied
    # several times over, each in one uninterruptible memcpy).
    unpacker = msgpack.Unpacker(object_hook=object_hook, list_hook=list_hook, max_buffer_size=len(data),
                                read_size=len(data), **_unpack_options(limits, len(data)))
    view = memoryview(data).cast("B")
    total = len(view)
    for start in range(0, total, step_bytes):
        unpacker.feed(view[start:start + step_bytes])
        try:
            value = unpacker.unpack()
        except msgpack.OutOfData:
            yield
            continue
        except _MSGPACK_ERRORS as exc:
            raise _as_decode_error(exc) from exc
        if unpacker.tell() != total:
            raise DecodeError("trailing bytes after the msgpack document")
        break
    else:
        raise DecodeError("malformed msgpack (truncated)")
    if count[0] > limits.max_depth:
        yield from _depth_steps(value, limits.max_depth)
    return value
