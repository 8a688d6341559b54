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
  types, containers nested at most `max_depth` deep and at most `max_container_len` items each, and
  at most `max_containers` maps and arrays holding at most `max_items` entries in all (counted
  while it decodes: a 2.9 MB frame of empty maps is refused after `max_containers` of them, not
  after building 2.9 M dicts);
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

Bounded time per call: `unpackb` decodes in one call; its cost is bounded by the limits above
(scalars inside containers that have not closed yet are counted when they close, so at most
`max_container_len` x 1024 of them, msgpack's nesting limit, go uncounted; a declared length never
exceeds the frame's size, so headers alone cannot make msgpack allocate).
`decode_steps` is the same decoder as a generator that consumes at most `step_bytes` of input
(128 KiB: a few ms of work, whatever the bytes are) between yields, so an event loop can serve
others between steps (``safecontract.proxy.service.cooperative``) and stop at a deadline.
`scan_steps` (``wire.msgpack_scan``) accepts exactly the frames `unpackb` accepts without decoding
them (bin payloads are skipped by their length) and returns only a few top-level values: the
proxy's check of a robot observation it forwards verbatim.

Decoded arrays are **read-only, zero-copy views** over a bytes object that msgpack allocated for the
frame (as in openpi): decoding a (50, 14) chunk or a 150 kB image costs no extra copy, and the view
never aliases the caller's buffer. Pass `copy=True` for writable arrays. Strings: `U`/`S` arrays are
accepted because they are plain fixed-width data (no pointers); openpi itself never needs them
(prompts travel as msgpack str).

This module is the public API; the limits and the dtype whitelist live in `wire.limits`, the decoder
in `wire.msgpack_decode`.
"""

from __future__ import annotations

import threading
from typing import Any

import msgpack
import numpy as np

from safecontract.wire.limits import DEFAULT_LIMITS, GEN_KEY, ND_KEY, DecodeError, WireLimits, is_supported_dtype
from safecontract.wire.msgpack_decode import STEP_BYTES, decode_steps, unpackb
from safecontract.wire.msgpack_scan import scan_steps

__all__ = [
    "DEFAULT_LIMITS",
    "STEP_BYTES",
    "DecodeError",
    "WireLimits",
    "decode_steps",
    "is_supported_dtype",
    "packb",
    "scan_steps",
    "unpackb",
]


# --------------------------------------------------------------------------------------- encoding


# is_supported_dtype's verdicts for numeric dtypes (a finite set): a regex match per packed array
# showed in the proxy's profile. String dtypes are not cached (unbounded set).
_NUMERIC_VERDICTS: dict[np.dtype, bool] = {}


def _supported(dtype: np.dtype) -> bool:
    verdict = _NUMERIC_VERDICTS.get(dtype)
    if verdict is None:
        verdict = is_supported_dtype(dtype)
        if dtype.kind in "biuf":
            _NUMERIC_VERDICTS[dtype] = verdict
    return verdict


def _pack_default(obj: Any) -> Any:
    """msgpack `default` hook: openpi's `pack_array`, restricted to dtypes our decoder accepts.

    openpi only rejects kinds V, O, c; we additionally refuse what no conforming decoder may read
    (datetime, longdouble, zero-width strings) so a SafeContract peer never emits a frame it would
    reject itself. For every accepted value the output is byte-identical to openpi's.
    """
    if isinstance(obj, np.ndarray):
        if not _supported(obj.dtype):
            raise ValueError(f"Unsupported dtype: {obj.dtype}")
        return {
            ND_KEY: True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        if not is_supported_dtype(obj.dtype):
            raise ValueError(f"Unsupported dtype: {obj.dtype}")
        return {
            GEN_KEY: True,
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
