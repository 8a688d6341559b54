"""What the wire decoder accepts: `WireLimits`, `DecodeError`, the dtype whitelist and the openpi
marker keys. Shared by the encoder (`msgpack_numpy`) and the decoder (`msgpack_decode`); the format
itself is described in `msgpack_numpy`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

ND_KEY = b"__ndarray__"
GEN_KEY = b"__npgeneric__"
ND_KEYS = frozenset((ND_KEY, b"data", b"dtype", b"shape"))
GEN_KEYS = frozenset((GEN_KEY, b"data", b"dtype"))

# Whitelisted dtype strings (numpy `dtype.str` form, optional byte-order char). Matched before
# np.dtype() ever sees the string, so no exotic dtype parser path is reachable from the wire.
NUMERIC_DTYPE_RE = re.compile(r"[<>|=]?(?:b1|[iu][1248]|f[248])")
STRING_DTYPE_RE = re.compile(r"[<>|=]?([SU])([1-9][0-9]{0,8})")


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
    max_container_len: items of any one msgpack map or array. Small on purpose: msgpack builds the
        items of a container before it closes, and containers nest up to 1024 deep (its stack), so
        this bounds the work a frame can cause before a limit is seen (4096 x 1024 items).
    max_containers: maps and arrays in the whole frame (ndarray / npgeneric maps included).
    max_items: entries of all maps and arrays of the frame together (a map entry counts once).
    max_str_bytes: length of any msgpack str (bytes).
    max_str_itemsize: characters of one element of a `U<n>` / `S<n>` array.
    allow_strings: accept `U`/`S` arrays and scalars at all.
    """

    max_frame_bytes: int = 64 * 1024 * 1024
    max_depth: int = 32
    max_ndim: int = 8
    max_elements: int = 1 << 26
    max_container_len: int = 1 << 12
    max_containers: int = 1 << 14
    max_items: int = 1 << 17
    max_str_bytes: int = 1 << 20
    max_str_itemsize: int = 4096
    allow_strings: bool = True

    def __post_init__(self) -> None:
        for name in ("max_frame_bytes", "max_depth", "max_ndim", "max_elements", "max_container_len",
                     "max_containers", "max_items", "max_str_bytes", "max_str_itemsize"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"WireLimits.{name} must be a positive int, got {value!r}")
        if self.max_ndim > 32:
            raise ValueError("WireLimits.max_ndim must be <= 32 (numpy's own limit is 64)")


DEFAULT_LIMITS = WireLimits()



def is_supported_dtype(dtype: np.dtype, *, allow_strings: bool = True) -> bool:
    """True if arrays of `dtype` survive a round trip through this codec (same dtype.str)."""
    s = dtype.str
    if NUMERIC_DTYPE_RE.fullmatch(s):
        return True
    return allow_strings and STRING_DTYPE_RE.fullmatch(s) is not None
