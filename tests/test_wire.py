"""Wire codec: byte compatibility with openpi_client.msgpack_numpy and decoder validation.

openpi's own decoder is only ever fed frames produced by a packer from a whitelisted dtype: a
crafted `|O` frame would make it read pointers and segfault the test process.
"""

from __future__ import annotations

import math
import threading

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from openpi_client import msgpack_numpy as openpi

from safecontract.wire.msgpack_numpy import DEFAULT_LIMITS, DecodeError, WireLimits, is_supported_dtype, packb, unpackb

NUMERIC = [f"{o}{c}" for o in "<>" for c in ("i2", "i4", "i8", "u2", "u4", "u8", "f2", "f4", "f8")]
NUMERIC += ["|b1", "|i1", "|u1"]
STRINGS = ["<U1", "<U3", ">U2", "|S1", "|S4"]
ALL_DTYPES = NUMERIC + STRINGS

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _arrays(dtypes: list[str] = ALL_DTYPES) -> st.SearchStrategy[np.ndarray]:
    shapes = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)
    return st.sampled_from(dtypes).flatmap(lambda d: hnp.arrays(np.dtype(d), shapes))


def _scalars() -> st.SearchStrategy[np.generic]:
    return st.one_of(
        st.booleans().map(np.bool_),
        st.integers(-(2**7), 2**7 - 1).map(np.int8),
        st.integers(-(2**63), 2**63 - 1).map(np.int64),
        st.integers(0, 2**64 - 1).map(np.uint64),
        st.integers(0, 2**16 - 1).map(np.uint16),
        st.floats(width=32, allow_nan=True).map(np.float32),
        st.floats(width=16, allow_nan=True).map(np.float16),
    )


def _leaves() -> st.SearchStrategy:
    return st.one_of(
        _arrays(),
        _scalars(),
        st.none(),
        st.booleans(),
        st.integers(-(2**63), 2**64 - 1),
        st.floats(allow_nan=False),
        st.text(max_size=8),
        st.binary(max_size=8),
        st.floats(allow_nan=False).map(np.float64),  # packs natively as a float (openpi quirk)
    )


def _documents() -> st.SearchStrategy:
    return st.recursive(
        _leaves(),
        lambda children: st.one_of(
            st.lists(children, max_size=3),
            st.tuples(children, children),
            st.dictionaries(st.text(max_size=6), children, max_size=3),
        ),
        max_leaves=10,
    )


def _same(got: object, want: object) -> bool:
    """Structural equality with the codec's documented mapping (tuple -> list, np.float64 -> float)."""
    if isinstance(want, np.ndarray):
        return (isinstance(got, np.ndarray) and got.dtype.str == want.dtype.str
                and got.shape == want.shape and got.tobytes() == want.tobytes())
    if isinstance(want, np.float64):
        return type(got) is float and (got == float(want) or (math.isnan(got) and math.isnan(want)))
    if isinstance(want, np.generic):
        return (type(got) is type(want) and got.dtype.str == want.dtype.str
                and got.tobytes() == want.tobytes())
    if isinstance(want, dict):
        return (isinstance(got, dict) and got.keys() == want.keys()
                and all(_same(got[k], want[k]) for k in want))
    if isinstance(want, (list, tuple)):
        return isinstance(got, list) and len(got) == len(want) and all(map(_same, got, want))
    if isinstance(want, float):
        return type(got) is float and (got == want or (math.isnan(got) and math.isnan(want)))
    return type(got) is type(want) and got == want


# ------------------------------------------------------------------------------ compatibility


@SETTINGS
@given(_arrays())
def test_array_roundtrip_is_identity(arr: np.ndarray) -> None:
    out = unpackb(packb(arr))
    assert _same(out, arr)
    assert not out.flags.writeable  # read-only zero-copy view, like openpi
    writable = unpackb(packb(arr), copy=True)
    assert _same(writable, arr) and writable.flags.writeable


@SETTINGS
@given(_documents())
def test_bytes_identical_to_openpi_and_cross_decodable(doc: object) -> None:
    ours = packb(doc)
    theirs = openpi.packb(doc)
    assert ours == theirs
    assert _same(unpackb(theirs), doc)        # we read what openpi writes
    assert _same(openpi.unpackb(ours), doc)   # openpi reads what we write (whitelisted dtypes only)


@SETTINGS
@given(_arrays(NUMERIC))
def test_openpi_packer_instance_matches(arr: np.ndarray) -> None:
    # WebsocketClientPolicy sends with msgpack_numpy.Packer().pack, not packb.
    assert openpi.Packer().pack({"a": arr}) == packb({"a": arr})


def test_non_contiguous_and_fortran_arrays_pack_in_c_order() -> None:
    base = np.arange(24, dtype=np.float32).reshape(4, 6)
    for arr in (base.T, base[:, ::2], np.asfortranarray(base)):
        assert packb(arr) == openpi.packb(arr)
        assert np.array_equal(unpackb(packb(arr)), arr)


def test_verified_example_bytes() -> None:
    # protocols.md §1.3, verified against openpi on a live connection.
    want = (b"\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4\x08\x00\x00\x80\x3f\x00\x00\x00\x40"
            b"\xc4\x05dtype\xa3<f4\xc4\x05shape\x91\x02")
    assert packb(np.array([1.0, 2.0], np.float32)) == want


def test_documented_quirks() -> None:
    out = unpackb(packb({"f64": np.float64(1.5), "s": np.str_("x"), "b": np.bytes_(b"y"),
                         "t": (1, 2), "f32": np.float32(1.5), "bool": np.bool_(True)}))
    assert type(out["f64"]) is float and type(out["s"]) is str and type(out["b"]) is bytes
    assert out["t"] == [1, 2]
    assert type(out["f32"]) is np.float32 and type(out["bool"]) is np.bool_
    # np.float32 travels as a msgpack float64 with dtype "<f4" (verified in protocols.md).
    assert b"\xcb\x3f\xf8" in packb(np.float32(1.5))
    # str marker keys are not markers: a JS client's {"__ndarray__": ...} stays a plain dict.
    plain = {"__ndarray__": True, "data": b"\x00", "dtype": "|u1", "shape": [1]}
    assert unpackb(packb(plain)) == plain


def test_big_endian_and_zero_size_and_0d() -> None:
    for arr in (np.arange(3, dtype=">f4"), np.zeros((0, 7), "<f8"), np.array(3, dtype="<i4"),
                np.zeros((2, 0, 3), "|u1")):
        out = unpackb(packb(arr))
        assert out.dtype.str == arr.dtype.str and out.shape == arr.shape
        assert np.array_equal(out, arr)


def test_zero_copy_views_own_no_caller_buffer() -> None:
    frame = bytearray(packb(np.arange(4, dtype=np.int32)))
    out = unpackb(frame)
    frame[-20:] = b"\x00" * 20  # mutating the caller's buffer must not change the decoded array
    assert np.array_equal(out, np.arange(4))
    assert isinstance(out.base, bytes)


def test_pack_rejects_unsupported_dtypes() -> None:
    for bad in (np.array([object()]), np.zeros(2, np.complex64), np.zeros(2, "V4"),
                np.zeros(2, "M8[ns]"), np.zeros(2, np.longdouble), np.complex128(1j)):
        with pytest.raises(ValueError, match="Unsupported dtype"):
            packb(bad)
    with pytest.raises(TypeError):
        packb({"x": object()})
    assert unpackb(packb({"ok": 1})) == {"ok": 1}  # the per-thread packer survives a failure


def test_packb_is_thread_safe() -> None:
    arrays = [np.full((50, 14), i, np.float32) for i in range(8)]
    errors: list[str] = []

    def work(i: int) -> None:
        for _ in range(200):
            if packb(arrays[i]) != openpi.packb(arrays[i]):
                errors.append(f"thread {i}")
                return

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_is_supported_dtype() -> None:
    assert is_supported_dtype(np.dtype("<f4")) and is_supported_dtype(np.dtype("|b1"))
    assert is_supported_dtype(np.dtype("<U3")) and not is_supported_dtype(np.dtype("<U3"), allow_strings=False)
    for bad in ("O", "c8", "V4", "M8[s]", "m8[s]", "f4,f4", "(2,)f4"):
        assert not is_supported_dtype(np.dtype(bad))


# ------------------------------------------------------------------------------ decoder checks


def _nd(dtype: object = "<f4", shape: object = (2,), data: object = b"\x00" * 8, **extra: object) -> bytes:
    """A crafted openpi-style ndarray frame (never decoded by openpi in this process)."""
    m: dict = {b"__ndarray__": True, b"data": data, b"dtype": dtype,
               b"shape": list(shape) if isinstance(shape, tuple) else shape}
    m.update(extra)
    return msgpack.packb(m)


def _reason(frame: object, **kw: object) -> str:
    with pytest.raises(DecodeError) as info:
        unpackb(frame, **kw)  # type: ignore[arg-type]
    assert isinstance(info.value, ValueError)
    assert info.value.reason == str(info.value) and len(info.value.reason) < 120
    return info.value.reason


def test_object_dtype_is_rejected_not_crashed() -> None:
    # openpi's decoder would treat these 8 bytes as a PyObject* and segfault on access.
    assert "unsupported dtype" in _reason(_nd("|O", (1,), b"\x41" * 8))
    assert "unsupported dtype" in _reason(_nd("O", (1,), b"\x41" * 8))


@pytest.mark.parametrize("dtype", ["|V8", "<c8", "<c16", "<M8[ns]", "<m8[s]", "<f16", "f4,f4", "(2,)<f4",
                                   "<U0", "|S0", "<f3", "float32", "d", "<f4 ", "", "|b2", "<U1x"])
def test_dtype_whitelist(dtype: str) -> None:
    assert "dtype" in _reason(_nd(dtype, (1,), b"\x00" * 8))


def test_dtype_must_be_str() -> None:
    assert "str" in _reason(_nd(b"<f4"))


def test_string_dtypes_policy() -> None:
    assert "string arrays are not accepted" in _reason(packb(np.array(["a"])), limits=WireLimits(allow_strings=False))
    assert "too wide" in _reason(_nd("<U5000", (1,), b"\x00" * 20000))
    assert np.array_equal(unpackb(packb(np.array(["ab", "c"]))), np.array(["ab", "c"]))


@pytest.mark.parametrize("size", [7, 9, 0, 16])
def test_data_length_must_be_exact(size: int) -> None:
    assert "length" in _reason(_nd("<f4", (2,), b"\x00" * size))


@pytest.mark.parametrize("shape", [[-1], [True], [2.0], ["2"], [None], [[2]], 2, "2", None])
def test_shape_entries(shape: object) -> None:
    assert "shape" in _reason(_nd("<f4", shape, b"\x00" * 8))


def test_rank_and_size_bounds() -> None:
    assert "rank" in _reason(_nd("|u1", [1] * 9, b"\x00"))
    assert unpackb(_nd("|u1", [1] * 8, b"\x00")).shape == (1,) * 8
    small = WireLimits(max_elements=100)
    assert "too many elements" in _reason(_nd("|u1", (11, 10), b"\x00" * 110), limits=small)
    # Zero-size arrays with an absurd dimension are still bounded.
    assert "dimension too large" in _reason(_nd("|u1", (0, 10**12), b""))
    assert "frame too large" in _reason(packb(np.zeros(100, np.uint8)), limits=WireLimits(max_frame_bytes=64))


def test_marker_maps_must_be_exact() -> None:
    assert "exactly" in _reason(msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4"}))
    assert "exactly" in _reason(_nd(extra=b"x"))
    assert "exactly" in _reason(_nd(x=1))
    not_marked = {b"__ndarray__": False, b"data": b"\x00" * 4, b"dtype": "<f4", b"shape": [1]}
    assert "marker" in _reason(msgpack.packb(not_marked))
    assert "bin" in _reason(_nd("<f4", (1,), "abcd"))
    nested = {b"__ndarray__": True, b"data": {b"__ndarray__": True, b"data": b"\x00", b"dtype": "|u1", b"shape": [1]},
              b"dtype": "|u1", b"shape": [1]}
    assert "bin" in _reason(msgpack.packb(nested))


def test_invalid_bool_and_unicode_contents() -> None:
    assert "0/1" in _reason(_nd("|b1", (3,), b"\x00\x01\x02"))
    assert "code points" in _reason(_nd("<U1", (1,), (0x110000).to_bytes(4, "little")))
    assert "code points" in _reason(_nd("<U1", (1,), (0xD800).to_bytes(4, "little")))
    assert "code points" in _reason(_nd(">U1", (1,), (0x110000).to_bytes(4, "big")))
    assert unpackb(_nd(">U1", (1,), (0x41).to_bytes(4, "big")))[0] == "A"


@pytest.mark.parametrize("data,dtype", [(300, "|i1"), (-1, "<u4"), (True, "<i4"), (1.5, "<i8"), (1, "|b1"),
                                        ("1", "<f4"), (b"x", "<f4"), (None, "<f8"), (2**64 - 1, "<i8"),
                                        (-(2**63), "<u8"), ("toolong", "<U2"), (1, "|O"), (1, "<c8")])
def test_npgeneric_checks(data: object, dtype: str) -> None:
    _reason(msgpack.packb({b"__npgeneric__": True, b"data": data, b"dtype": dtype}))


def test_npgeneric_valid_and_extra_keys() -> None:
    assert unpackb(msgpack.packb({b"__npgeneric__": True, b"data": 3, b"dtype": "<f4"})) == np.float32(3)
    assert "exactly" in _reason(msgpack.packb({b"__npgeneric__": True, b"data": 3, b"dtype": "<f4", b"shape": []}))
    assert "exactly" in _reason(msgpack.packb({b"__npgeneric__": True, b"data": 3}))


def test_nesting_depth() -> None:
    limits = WireLimits(max_depth=5)
    assert unpackb(b"\x91" * 5 + b"\x00", limits=limits) is not None
    assert "nested" in _reason(b"\x91" * 6 + b"\x00", limits=limits)
    deep_map = {"a": 0}
    for _ in range(5):
        deep_map = {"a": deep_map}
    assert "nested" in _reason(packb(deep_map), limits=limits)
    # Past msgpack's own C stack limit: still a DecodeError, not a crash.
    assert "nested" in _reason(b"\x91" * 5000 + b"\x00")
    # Wide but shallow frames (many containers) are fine.
    wide = {str(i): [i, [i]] for i in range(200)}
    assert unpackb(packb(wide)) == {k: [v[0], [v[0]]] for k, v in wide.items()}


@pytest.mark.parametrize("frame", [
    b"",                                    # empty
    b"\xc1",                                # never-used byte
    b"\x82\xa1a",                           # truncated map
    packb({"a": 1}) + b"\x00",              # trailing bytes
    b"\xd4\x01\x00",                        # fixext 1
    b"\xc7\x00\x05",                        # ext 8 with length 0
    b"\xd6\xff\x00\x00\x00\x00",            # msgpack timestamp ext
    msgpack.packb({1: 2}),                  # int map key (strict_map_key)
    b"\x81\x91\x00\x00",                    # array as map key
    b"\xa2\xff\xfe",                        # invalid UTF-8 in str
    b"\xdd\xff\xff\xff\xff",                # array claiming 4G items
    b"\xc6\xff\xff\xff\xff",                # bin claiming 4 GiB
])
def test_malformed_msgpack(frame: bytes) -> None:
    _reason(frame)


def test_container_and_str_limits() -> None:
    limits = WireLimits(max_container_len=10, max_str_bytes=4)
    assert unpackb(packb(list(range(10))), limits=limits) == list(range(10))
    _reason(packb(list(range(11))), limits=limits)
    _reason(packb({str(i): i for i in range(11)}), limits=limits)
    _reason(packb("hello"), limits=limits)


def test_text_and_non_bytes_input() -> None:
    assert "text" in _reason("hello")
    assert "bytes" in _reason(123)
    assert unpackb(memoryview(packb([1, 2]))) == [1, 2]


def test_limits_validation() -> None:
    with pytest.raises(ValueError):
        WireLimits(max_depth=0)
    with pytest.raises(ValueError):
        WireLimits(max_ndim=40)
    assert DEFAULT_LIMITS.max_frame_bytes >= 4 * 640 * 480 * 3


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_raise_decode_error(frame: bytes) -> None:
    try:
        unpackb(frame)
    except DecodeError:
        pass


@settings(max_examples=300, deadline=None)
@given(_documents(), st.data())
def test_mutated_frames_only_raise_decode_error(doc: object, data: st.DataObject) -> None:
    frame = bytearray(packb({"obs": doc}))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(frame) - 1))
        frame[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(frame)))
    try:
        out = unpackb(bytes(frame[:cut]))
    except DecodeError:
        return
    # Whatever decodes must be safe to touch: every array has a whitelisted dtype and exact size.
    stack = [out]
    while stack:
        node = stack.pop()
        if isinstance(node, np.ndarray):
            assert is_supported_dtype(node.dtype)
            node.tobytes()
            np.array(node, copy=True)
        elif isinstance(node, dict):
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)

