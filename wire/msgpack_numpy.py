"""openpi's msgpack-numpy wire format, byte-compatible, with a validating decoder.

Encoding (`packb`) produces exactly the bytes `openpi_client.msgpack_numpy.packb` produces for every
value this module can also decode (protocols.md §1.3):

- an `np.ndarray` becomes a 4-entry map with **bin** keys, in this order:
  `b"__ndarray__": True, b"data": arr.tobytes() (C order), b"dtype": dtype.str (str), b"shape": [..]`;
- a numpy scalar that reaches msgpack's `default` hook (`np.bool_`, `np.int*`, `np.uint*`,
  `np.float16/32`) becomes `{b"__npgeneric__": True, b"data": obj.item(), b"dtype": dtype.str}`;
- `np.float64` and `np.str_` subclass `float`/`str`, so msgpack packs them natively: they decode as a
  plain Python `float`/`str` (openpi's quirk, kept on purpose). `np.bytes_` likewise packs as bin;
- tuples become msgpack arrays (decode as lists), `bytes` become bin, `str` becomes str.

Decoding (`unpackb`) reads everything openpi writes, but never trusts the peer. A frame is rejected
with `DecodeError` (never a crash, never a segfault) unless:

- it is at most `max_frame_bytes` long and is exactly one well-formed msgpack document, with no ext
  types, containers nested at most `max_depth` deep and at most `max_container_len` items each;
- every map carrying a marker key (`b"__ndarray__"` / `b"__npgeneric__"`) has exactly the keys
  openpi writes, with the right value types, and the marker value `True`;
- the dtype string is on the whitelist: bool `b1`, ints `i1 i2 i4 i8`, unsigned `u1 u2 u4 u8`,
  floats `f2 f4 f8` (any byte order), and, unless `allow_strings=False`, fixed-width strings `S<n>`
  / `U<n>` with `1 <= n <= max_str_itemsize`. Never `|O` (openpi would read the bytes as object
  pointers and segfault), never void/structured/subarray, complex, datetime or `f16` (longdouble is
  platform dependent);
- `shape` is a list of at most `max_ndim` non-negative ints (bools rejected), each `<= max_elements`,
  with at most `max_elements` elements in total, and `len(data) == prod(shape) * itemsize` exactly
  (openpi silently ignores trailing bytes);
- bool arrays contain only bytes 0/1, `U` arrays only valid code points (no surrogates), so that no
  decoded value is a numpy object with undefined contents.

Decoded arrays are **read-only, zero-copy views** over a bytes object that msgpack allocated for the
frame (as in openpi): decoding a (50, 14) chunk or a 150 kB image costs no extra copy, and the view
never aliases the caller's buffer. Pass `copy=True` for writable arrays. Strings: `U`/`S` arrays are
accepted because they are plain fixed-width data (no pointers); openpi itself never needs them
(prompts travel as msgpack str).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "DEFAULT_LIMITS",
    "DecodeError",
    "WireLimits",
    "is_supported_dtype",
    "packb",
    "unpackb",
]

_ND_KEY = b"__ndarray__"
_GEN_KEY = b"__npgeneric__"
_ND_KEYS = frozenset((_ND_KEY, b"data", b"dtype", b"shape"))
_GEN_KEYS = frozenset((_GEN_KEY, b"data", b"dtype"))

# Whitelisted dtype strings (numpy `dtype.str` form, optional byte-order char). Matched before
# np.dtype() ever sees the string, so no exotic dtype parser path is reachable from the wire.
_NUMERIC_DTYPE_RE = re.compile(r"[<>|=]?(?:b1|[iu][1248]|f[248])")
_STRING_DTYPE_RE = re.compile(r"[<>|=]?([SU])([1-9][0-9]{0,8})")


class DecodeError(ValueError):
    """A frame that failed validation. `reason` is short and safe to send back to the peer."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class WireLimits:
    """Bounds enforced by `unpackb`. Defaults fit several 640x480 RGB cameras plus state.

    max_frame_bytes: total encoded frame size (bytes).
    max_depth: container nesting depth; the top-level map is depth 1, an array map counts as a leaf.
    max_ndim: rank of any decoded array.
    max_elements: elements of any one array (and bound on every shape entry).
    max_container_len: items of any one msgpack map or array.
    max_str_bytes: length of any msgpack str (bytes).
    max_str_itemsize: characters of one element of a `U<n>` / `S<n>` array.
    allow_strings: accept `U`/`S` arrays and scalars at all.
    """

    max_frame_bytes: int = 64 * 1024 * 1024
    max_depth: int = 32
    max_ndim: int = 8
    max_elements: int = 1 << 26
    max_container_len: int = 1 << 16
    max_str_bytes: int = 1 << 20
    max_str_itemsize: int = 4096
    allow_strings: bool = True

    def __post_init__(self) -> None:
        for name in ("max_frame_bytes", "max_depth", "max_ndim", "max_elements", "max_container_len",
                     "max_str_bytes", "max_str_itemsize"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"WireLimits.{name} must be a positive int, got {value!r}")
        if self.max_ndim > 32:
            raise ValueError("WireLimits.max_ndim must be <= 32 (numpy's own limit is 64)")


DEFAULT_LIMITS = WireLimits()


# --------------------------------------------------------------------------------------- encoding


def is_supported_dtype(dtype: np.dtype, *, allow_strings: bool = True) -> bool:
    """True if arrays of `dtype` survive a round trip through this codec (same dtype.str)."""
    s = dtype.str
    if _NUMERIC_DTYPE_RE.fullmatch(s):
        return True
    return allow_strings and _STRING_DTYPE_RE.fullmatch(s) is not None


def _pack_default(obj: Any) -> Any:
    """msgpack `default` hook: openpi's `pack_array`, restricted to dtypes our decoder accepts.

    openpi only rejects kinds V, O, c; we additionally refuse what no conforming decoder may read
    (datetime, longdouble, zero-width strings) so a SafeContract peer never emits a frame it would
    reject itself. For every accepted value the output is byte-identical to openpi's.
    """
    if isinstance(obj, np.ndarray):
        if not is_supported_dtype(obj.dtype):
            raise ValueError(f"Unsupported dtype: {obj.dtype}")
        return {
            _ND_KEY: True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        if not is_supported_dtype(obj.dtype):
            raise ValueError(f"Unsupported dtype: {obj.dtype}")
        return {
            _GEN_KEY: True,
            b"data": obj.item(),
            b"dtype": obj.dtype.str,
        }
    # Same as openpi: anything else goes back to msgpack, which raises TypeError for unknown types.
    return obj


# msgpack Packers are not thread-safe; the policy server packs on the event loop while the proxy
# may pack from worker threads, so each thread gets its own (reusing one saves ~1 µs per call).
_tls = threading.local()


def _packer() -> msgpack.Packer:
    packer = getattr(_tls, "packer", None)
    if packer is None:
        packer = msgpack.Packer(default=_pack_default)
        _tls.packer = packer
    return packer


def packb(obj: Any) -> bytes:
    """Encode `obj` exactly as `openpi_client.msgpack_numpy.packb` would.

    Raises ValueError for arrays/scalars of unsupported dtypes and TypeError for objects msgpack
    cannot encode. A failed pack leaves the per-thread packer reusable.
    """
    packer = _packer()
    try:
        return packer.pack(obj)
    except BaseException:
        packer.reset()  # drop a partially written buffer before the next call
        raise


# --------------------------------------------------------------------------------------- decoding


# Parsed numeric dtypes by wire string; the whitelist is finite (4 byte-order chars x 12), so the
# cache is bounded. String dtypes are not cached (unbounded set) and depend on the limits.
_NUMERIC_DTYPES: dict[str, np.dtype] = {}


def _parse_dtype(value: Any, limits: WireLimits) -> np.dtype:
    if not isinstance(value, str):
        raise DecodeError("ndarray dtype must be a msgpack str")
    cached = _NUMERIC_DTYPES.get(value)
    if cached is not None:
        return cached
    if _NUMERIC_DTYPE_RE.fullmatch(value):
        dtype = np.dtype(value)
        _NUMERIC_DTYPES[value] = dtype
        return dtype
    m = _STRING_DTYPE_RE.fullmatch(value)
    if m is not None:
        if not limits.allow_strings:
            raise DecodeError("string arrays are not accepted")
        if int(m.group(2)) > limits.max_str_itemsize:
            raise DecodeError("string dtype too wide")
        return np.dtype(value)
    raise DecodeError("unsupported dtype (allowed: bool, int, uint, float16/32/64, S<n>, U<n>)")


def _check_contents(arr: np.ndarray) -> None:
    """Reject byte patterns that are not valid values of the dtype (bool, unicode)."""
    if arr.size == 0:
        return
    kind = arr.dtype.kind
    flat = arr.reshape(-1)  # a 0-d array cannot be viewed with a different itemsize
    if kind == "b":
        if flat.view(np.uint8).max() > 1:
            raise DecodeError("bool array holds bytes other than 0/1")
    elif kind == "U":
        order = ">" if arr.dtype.byteorder == ">" else "<"
        codes = flat.view(np.dtype(f"{order}u4"))
        if codes.max() > 0x10FFFF or np.any((codes >= 0xD800) & (codes <= 0xDFFF)):
            raise DecodeError("unicode array holds invalid code points")


def _decode_ndarray(obj: dict, limits: WireLimits, copy: bool) -> np.ndarray:
    if obj.keys() != _ND_KEYS:
        raise DecodeError("ndarray map must have exactly __ndarray__, data, dtype, shape")
    if obj[_ND_KEY] is not True:
        raise DecodeError("ndarray marker must be true")
    data = obj[b"data"]
    if not isinstance(data, bytes):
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
    arr = np.ndarray(shape=tuple(shape), dtype=dtype, buffer=data)
    _check_contents(arr)
    return arr.copy() if copy else arr


def _decode_generic(obj: dict, limits: WireLimits) -> np.generic:
    if obj.keys() != _GEN_KEYS:
        raise DecodeError("npgeneric map must have exactly __npgeneric__, data, dtype")
    if obj[_GEN_KEY] is not True:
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

    The hooks count containers: a document with no more containers than `max_depth` cannot be
    nested too deeply, so the depth walk is skipped for ordinary frames (a handful of maps).
    """
    count = [0]

    def object_hook(obj: dict) -> Any:
        count[0] += 1
        # Same dispatch as openpi: marker key presence decides. Called bottom-up, so nested values
        # are already decoded (a nested array under b"data" then fails the bytes check).
        if _ND_KEY in obj:
            return _decode_ndarray(obj, limits, copy)
        if _GEN_KEY in obj:
            return _decode_generic(obj, limits)
        return obj

    def list_hook(obj: list) -> list:
        count[0] += 1
        return obj

    return object_hook, list_hook, count


def _ext_hook(code: int, data: bytes) -> Any:
    raise DecodeError("msgpack ext types are not accepted")


def _check_depth(root: Any, max_depth: int) -> None:
    """Iterative walk: containers (dict, list) nested deeper than `max_depth` are rejected."""
    if not isinstance(root, (dict, list)):
        return
    stack: list[tuple[Any, int]] = [(root, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > max_depth:
            raise DecodeError("frame nested too deeply")
        children = node.values() if isinstance(node, dict) else node
        for child in children:
            if isinstance(child, (dict, list)):
                stack.append((child, depth + 1))


def unpackb(data: bytes | bytearray | memoryview, *, limits: WireLimits = DEFAULT_LIMITS,
            copy: bool = False) -> Any:
    """Decode one frame written by openpi's (or our) `packb`, validating everything.

    Returns the decoded value: maps with str/bin keys as dicts, msgpack arrays as lists, ndarrays
    as read-only zero-copy views (writable copies with `copy=True`), numpy scalars as np.generic.
    Raises DecodeError (a ValueError) with a short, peer-safe `reason` for any invalid frame.
    """
    if isinstance(data, str):
        raise DecodeError("expected a binary frame, got text")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("expected bytes")
    if len(data) > limits.max_frame_bytes:
        raise DecodeError("frame too large")
    object_hook, list_hook, count = _make_hooks(limits, copy)
    try:
        value = msgpack.unpackb(
            data,
            object_hook=object_hook,
            list_hook=list_hook,
            ext_hook=_ext_hook,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=limits.max_str_bytes,
            max_bin_len=limits.max_frame_bytes,
            max_array_len=limits.max_container_len,
            max_map_len=limits.max_container_len,
            max_ext_len=0,
        )
    except DecodeError:
        raise
    except msgpack.exceptions.ExtraData as exc:
        raise DecodeError("trailing bytes after the msgpack document") from exc
    except msgpack.exceptions.StackError as exc:
        raise DecodeError("frame nested too deeply") from exc
    except (ValueError, TypeError, OverflowError, UnicodeDecodeError) as exc:
        # msgpack reports truncated input, bad bytes, non-str map keys, exceeded length limits and
        # invalid UTF-8 as ValueError/TypeError subclasses. Their text may quote peer data: keep
        # only the class name.
        raise DecodeError(f"malformed msgpack ({type(exc).__name__})") from exc
    except RecursionError as exc:  # defensive: msgpack's C stack limit should fire first
        raise DecodeError("frame nested too deeply") from exc
    if count[0] > limits.max_depth:
        _check_depth(value, limits.max_depth)
    return value
