"""Enforcer: modes, carried state, violation records, invalid input, and hypothesis properties.

The fast implementation (early return, per-joint re-convergence jumps) is checked against plain
per-step reference implementations written independently below.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.enforcement.enforcer import KINDS, Enforcer, EnforceResult, NoSafeActionError, Violation
from safecontract.proxy.enforcement.modes import Mode, check_mode, get_mode, mode_names, register_mode, unregister_mode

PROPS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------------------- helpers
def random_case(seed: int, *, accel: bool = False, wide: bool = False, dtype=np.float64, max_dim: int = 4):
    """A random contract and a list of raw chunks mixing random walks, jumps and out-of-bounds values."""
    rng = np.random.default_rng(seed)
    D = int(rng.integers(1, max_dim + 1))
    lower = rng.uniform(-5, 5, D)
    width = rng.uniform(0, 10, D) * (rng.random(D) > 0.1)  # sometimes a pinned joint (width 0)
    if wide:
        lower, width = np.full(D, -1e6), np.full(D, 2e6)
    upper = lower + width
    max_delta = np.where(rng.random(D) < 0.15, np.inf, rng.uniform(0.01, 3.0, D))
    max_accel = rng.uniform(0.005, 1.0, D) if accel else None
    contract = Contract(lower=lower, upper=upper, max_delta=max_delta, max_accel=max_accel)
    chunks = []
    pos = rng.uniform(lower - 1, upper + 1) if not wide else rng.uniform(-10, 10, D)
    for _ in range(int(rng.integers(1, 5))):
        H = int(rng.integers(1, 13))
        style = rng.integers(0, 4)
        if style == 0:  # uniform, often out of bounds
            ch = rng.uniform(lower - 3, upper + 3, (H, D)) if not wide else rng.uniform(-50, 50, (H, D))
        elif style == 1:  # smooth walk with occasional jumps
            steps = rng.normal(0, 0.5, (H, D))
            steps[rng.random((H, D)) < 0.1] *= 20
            ch = pos + np.cumsum(steps, axis=0)
        elif style == 2:  # constant
            ch = np.tile(pos, (H, 1))
        else:  # tiny steps (mostly compliant)
            ch = pos + np.cumsum(rng.normal(0, 0.005, (H, D)), axis=0)
        pos = ch[-1]
        chunks.append(ch.astype(dtype))
    K = None if rng.random() < 0.4 else int(rng.integers(1, 13))
    return contract, chunks, K


def executed_stream(results: list[EnforceResult], K: int | None, hist0: np.ndarray | None = None) -> list[np.ndarray]:
    """Per chunk: the carried predecessors (up to 3, float64) the chunk was enforced against."""
    hist = np.empty((0, results[0].actions.shape[1])) if hist0 is None else hist0
    preds = []
    for r in results:
        preds.append(hist)
        k = len(r.actions) if K is None else min(K, len(r.actions))
        hist = np.concatenate([hist, r.actions[:k].astype(np.float64)])[-3:]
    return preds


def expected_dtype(contract: Contract, dtype) -> np.dtype:
    """The input float dtype, unless some joint's [lower, upper] holds no value of it (documented
    fallback to float64, e.g. a pinned joint at 0.1 with float32 input)."""
    dt = np.dtype(dtype)
    if dt == np.float64:
        return dt
    lo, hi = contract.lower.astype(dt), contract.upper.astype(dt)
    lo = np.where(lo.astype(np.float64) < contract.lower, np.nextafter(lo, dt.type(np.inf)), lo)
    hi = np.where(hi.astype(np.float64) > contract.upper, np.nextafter(hi, dt.type(-np.inf)), hi)
    return dt if (lo <= hi).all() else np.dtype(np.float64)


def check_hard_limits(contract: Contract, out: np.ndarray, pred: np.ndarray) -> None:
    """Bounds, and velocity against the (in-bounds) predecessor, in float64 of the returned values."""
    x = out.astype(np.float64)
    assert np.isfinite(x).all()
    assert (x >= contract.lower).all() and (x <= contract.upper).all(), (x, contract.lower, contract.upper)
    ext = np.concatenate([pred[-1:], x])
    assert (np.abs(np.diff(ext, axis=0)) <= contract.max_delta).all(), np.abs(np.diff(ext, axis=0))


def has_violation(contract: Contract, raw: np.ndarray, hist: np.ndarray) -> bool:
    x = np.concatenate([hist, raw.astype(np.float64)])
    k = len(hist)
    bad = (raw < contract.lower).any() or (raw > contract.upper).any()
    d1 = np.diff(x, axis=0)
    bad |= bool((np.abs(d1) > contract.max_delta).any())
    if contract.max_accel is not None and len(d1) > 1:
        bad |= bool((np.abs(np.diff(d1, axis=0)) > contract.max_accel).any())
    del k
    return bool(bad)


def brake_ref(room: float, a: float) -> float:
    """Largest δ with δ + Σ_k max(0, δ - k a) <= room, found by walking the knots (independent of
    the closed form used by the implementation)."""
    if room <= 0 or a <= 0:
        return 0.0
    if math.isinf(a):
        return room
    n = 0
    while a * (n + 1) * (n + 2) / 2 <= room:
        n += 1
    return (room + a * n * (n + 1) / 2) / (n + 1)


def ref_clip_step(r, p, pp, lo, hi, v, a, v_true, a_true):
    """Identity on a step compliant with the true limits (and inside the braking envelope), else the
    clamp with the internal limits: bounds, acceleration ∩ braking envelope, velocity, bounds."""
    b = min(max(r, lo), hi)
    if p is None:
        return b
    d = r - p
    if not math.isinf(a):
        sl, sh = (-math.inf, math.inf) if pp is None else (p - pp - a, p - pp + a)
        if lo <= p <= hi:
            bl, bh = -brake_ref(p - lo, a), brake_ref(hi - p, a)
            if sl > bh:
                sh = sl
            elif sh < bl:
                sl = sh
            else:
                sl, sh = max(sl, bl), min(sh, bh)
        if b == r and abs(d) <= v_true and (pp is None or abs(d - (p - pp)) <= a_true) and sl <= d <= sh:
            return r
        b = min(max(b, p + sl), p + sh)
    elif b == r and abs(d) <= v_true:
        return r
    x = min(max(b, p - v), p + v)
    return min(max(x, lo), hi)


def reference(contract: Contract, mode: str, chunks, K, dtype) -> list[np.ndarray]:
    """Plain per-step reference of clip / scale (scale without acceleration limits).

    Uses the enforcer's documented internal limits (bounds rounded inward to the output dtype,
    rate limits tightened by a few ulps) for computed steps, and rounds each computed step to the
    output dtype before it becomes the next step's predecessor.
    """
    lim = Enforcer(contract, mode)._limits_for(np.dtype(dtype))
    out_t = lim.out_dtype.type
    hist = np.empty((0, contract.dim))
    outs = []
    for raw in chunks:
        raw = raw.astype(np.float64)
        H, D = raw.shape
        if not has_violation(contract, raw, hist):
            x = raw.copy()
        else:
            x = np.empty_like(raw)
            for t in range(H):
                seq = np.concatenate([hist, x[:t]])
                p = seq[-1] if len(seq) >= 1 else None
                pp = seq[-2] if len(seq) >= 2 else None
                if mode == "clip":
                    for j in range(D):
                        a = math.inf if lim.a_l is None else float(lim.a_l[j])
                        at = math.inf if lim.a is None else float(lim.a[j])
                        x[t, j] = ref_clip_step(float(raw[t, j]), None if p is None else float(p[j]),
                                                None if pp is None else float(pp[j]), float(lim.lo_l[j]),
                                                float(lim.hi_l[j]), float(lim.v_l[j]), a, float(lim.v[j]), at)
                else:
                    b = np.clip(raw[t], lim.lo_l, lim.hi_l)
                    if p is None:
                        x[t] = b
                    elif (b == raw[t]).all() and (np.abs(raw[t] - p) <= lim.v).all():
                        x[t] = raw[t]
                    else:
                        d = b - p
                        s = 1.0
                        for j in range(D):
                            if abs(d[j]) > lim.v_l[j]:
                                s = min(s, lim.v_l[j] / abs(d[j]))
                        y = b if s >= 1.0 else p + s * d
                        y = np.minimum(np.maximum(y, p - lim.v_l), p + lim.v_l)
                        x[t] = np.clip(y, lim.lo_l, lim.hi_l)
                x[t] = x[t].astype(out_t).astype(np.float64)
        out = x.astype(lim.out_dtype)
        outs.append(out)
        k = H if K is None else min(K, H)
        hist = np.concatenate([hist, out[:k].astype(np.float64)])[-3:]
    return outs


def run(contract, mode, chunks, K):
    e = Enforcer(contract, mode, executed_steps=K)
    step = 0
    results = []
    for i, ch in enumerate(chunks):
        results.append(e.enforce(ch, i, step))
        step += len(ch) if K is None else min(K, len(ch))
    return e, results


# ---------------------------------------------------------------------------------------- properties
@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["clip", "scale"]),
       dtype=st.sampled_from([np.float64, np.float32]))
def test_enforced_actions_respect_bounds_and_velocity(seed: int, mode: str, dtype) -> None:
    contract, chunks, K = random_case(seed, dtype=dtype, max_dim=8)
    _, results = run(contract, mode, chunks, K)
    for raw, res, pred in zip(chunks, results, executed_stream(results, K), strict=True):
        assert res.actions.shape == raw.shape and res.actions.dtype == expected_dtype(contract, dtype)
        assert res.modified.shape == (len(raw),) and res.modified.dtype == bool
        check_hard_limits(contract, res.actions, pred)
        assert not res.held


@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["clip", "scale"]),
       dtype=st.sampled_from([np.float64, np.float32]))
def test_fast_path_matches_per_step_reference(seed: int, mode: str, dtype) -> None:
    # up to 8 joints: clip switches from per-joint scalar loops to a per-step numpy loop at 4 joints
    contract, chunks, K = random_case(seed, dtype=dtype, max_dim=8)
    _, results = run(contract, mode, chunks, K)
    for res, ref in zip(results, reference(contract, mode, chunks, K, dtype), strict=True):
        np.testing.assert_array_equal(res.actions, ref)


@PROPS
@given(seed=st.integers(0, 2**32 - 1))
def test_clip_with_acceleration_matches_reference(seed: int) -> None:
    contract, chunks, K = random_case(seed, accel=True)
    _, results = run(contract, "clip", chunks, K)
    for res, ref in zip(results, reference(contract, "clip", chunks, K, np.float64), strict=True):
        np.testing.assert_allclose(res.actions, ref, rtol=0, atol=1e-9)


@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["clip", "scale"]))
def test_acceleration_enforced_when_bounds_are_far(seed: int, mode: str) -> None:
    # Far from the bounds every state is viable, so the limit must hold at every step from the third
    # executed action on, across chunk boundaries and with partial execution.
    contract, chunks, K = random_case(seed, accel=True, wide=True)
    _, results = run(contract, mode, chunks, K)
    for res, pred in zip(results, executed_stream(results, K), strict=True):
        check_hard_limits(contract, res.actions, pred)
        ext = np.concatenate([pred, res.actions])
        assert (np.abs(np.diff(ext, n=2, axis=0)) <= contract.max_accel).all()


@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["clip", "scale"]))
def test_acceleration_enforced_near_bounds_from_rest(seed: int, mode: str) -> None:
    # A session's first chunk starts without history (a viable state); the braking envelope then
    # keeps every later state viable, so acceleration holds even when the raw chunk rams a bound.
    contract, chunks, _ = random_case(seed, accel=True)
    res = Enforcer(contract, mode).enforce(chunks[0] * 3.0, 0, 0)
    x = res.actions
    check_hard_limits(contract, x, np.empty((0, contract.dim)))
    assert (np.abs(np.diff(x, n=2, axis=0)) <= contract.max_accel).all()


@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["clip", "scale"]), accel=st.booleans())
def test_idempotent_on_compliant_chunks(seed: int, mode: str, accel: bool) -> None:
    contract, chunks, K = random_case(seed, accel=accel)
    e = Enforcer(contract, mode, executed_steps=K)
    for i, ch in enumerate(chunks):
        before = copy.deepcopy(e)
        out = e.enforce(ch, i, 0).actions
        again = before.enforce(out, i, 0)
        if not accel:
            assert again.violations == []  # clip/scale output is always compliant
        if not again.violations:
            assert np.array_equal(again.actions, out) and not again.modified.any()
        np.testing.assert_array_equal(before.last_action, e.last_action)


@PROPS
@given(seed=st.integers(0, 2**32 - 1), dtype=st.sampled_from([np.float64, np.float32, np.float16]))
def test_monitor_is_bit_identical_and_records_match_reject(seed: int, dtype) -> None:
    contract, chunks, K = random_case(seed, dtype=dtype)
    _, mon = run(contract, "monitor", chunks, K)
    for raw, res in zip(chunks, mon, strict=True):
        assert res.actions.dtype == raw.dtype and res.actions.tobytes() == raw.tobytes()
        assert res.actions is not raw and not res.modified.any() and not res.held
    # reject holds exactly the chunks that monitor finds violations in (first chunk: same history).
    r = Enforcer(contract, "reject").enforce(chunks[0], 0, 0, hold_target=chunks[0][0])
    assert r.held == bool(mon[0].violations)
    assert [v.to_dict() for v in r.violations] == [v.to_dict() for v in mon[0].violations]


@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(mode_names()), bad=st.sampled_from(["nan", "inf", "-inf"]))
def test_non_finite_never_passes(seed: int, mode: str, bad: str) -> None:
    contract, chunks, K = random_case(seed)
    e = Enforcer(contract, mode, executed_steps=K)
    e.enforce(chunks[0], 0, 0, hold_target=chunks[0][0])  # (the robot's position, for a reject hold)
    last = e.last_action
    rng = np.random.default_rng(seed)
    ch = chunks[-1].copy()
    t, j = int(rng.integers(len(ch))), int(rng.integers(contract.dim))
    ch[t, j] = float(bad)
    res = e.enforce(ch, 1, 100)
    assert res.held and res.hold_reason.startswith("non_finite")
    assert np.isfinite(res.actions).all() and res.actions.shape == ch.shape
    assert all((a == last).all() for a in res.actions)
    assert [(v.kind, v.index, v.joint, v.step) for v in res.violations] == [("non_finite", t, j, 100 + t)]
    assert res.violations[0].magnitude == math.inf


# ---------------------------------------------------------------------------------------- examples
@pytest.fixture
def c2() -> Contract:
    return Contract(lower=[-1.0, 0.0], upper=[1.0, 10.0], max_delta=[0.1, 1.0])


def test_violation_records_and_global_steps(c2: Contract) -> None:
    e = Enforcer(c2, "monitor", executed_steps=2)
    e.enforce(np.array([[0.0, 5.0], [0.05, 5.5], [0.9, 9.0]]), 0, 0)  # only 2 executed: carry [0.05, 5.5]
    res = e.enforce(np.array([[0.3, 5.5], [0.3, 11.0]]), 1, 2)
    recs = [(v.step, v.chunk, v.index, v.joint, v.kind) for v in res.violations]
    # step 0: 0.3 - 0.05 = 0.25 > 0.1 against the carried, executed predecessor (not the unexecuted 0.9)
    assert recs == [(2, 1, 0, 0, "velocity"), (3, 1, 1, 1, "bounds"), (3, 1, 1, 1, "velocity")]
    v0, vb, vv = res.violations
    assert v0.value == pytest.approx(0.25) and v0.limit == 0.1 and v0.magnitude == pytest.approx(0.15)
    assert vb.value == 11.0 and vb.limit == 10.0 and vb.magnitude == pytest.approx(1.0)
    assert vv.value == pytest.approx(5.5) and vv.limit == 1.0 and vv.magnitude == pytest.approx(4.5)
    below = Enforcer(c2, "monitor").enforce(np.array([[-1.5, 5.0]]), 3, 7).violations
    assert [(v.kind, v.value, v.limit, v.magnitude, v.step) for v in below] == [("bounds", -1.5, -1.0, 0.5, 7)]


def test_violation_to_dict_is_strict_json_and_round_trips() -> None:
    v = Violation(5, 1, 2, 0, "non_finite", math.nan, math.nan, math.inf)
    d = v.to_dict()
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert d == {"step": 5, "chunk": 1, "index": 2, "joint": 0, "kind": "non_finite", "value": None,
                 "limit": None, "magnitude": None}
    w = Violation(3, 0, 3, 1, "velocity", -0.5, 0.1, 0.4)
    assert Violation.from_dict(w.to_dict()) == w
    with pytest.raises(ValueError, match="unknown violation kind"):
        Violation.from_dict({**w.to_dict(), "kind": "speed"})
    # the fast constructor used inside the enforcer yields equal, JSON-safe records
    rec = Enforcer(Contract.box(0.0, 1.0, 0.1, dim=1), "monitor").enforce(np.array([[2.0]], dtype=np.float32), 0, 0)
    assert rec.violations == [Violation(0, 0, 0, 0, "bounds", 2.0, 1.0, 1.0)]
    assert all(type(x) in (int, float, str) for x in rec.violations[0].to_dict().values())


def test_clip_is_the_papers_rule(c2: Contract) -> None:
    e = Enforcer(c2, "clip")
    e.reset(np.array([0.0, 5.0]))
    res = e.enforce(np.array([[0.5, 5.2], [2.0, 20.0], [0.25, 6.5]]), 0, 0)
    np.testing.assert_allclose(res.actions, [[0.1, 5.2], [0.2, 6.2], [0.25, 6.5]], atol=1e-12)
    assert res.modified.tolist() == [True, True, False]
    assert {v.kind for v in res.violations} == {"bounds", "velocity"}
    np.testing.assert_array_equal(e.last_action, res.actions[-1])


def test_scale_keeps_direction(c2: Contract) -> None:
    e = Enforcer(c2, "scale")
    e.reset(np.array([0.0, 5.0]))
    res = e.enforce(np.array([[0.4, 6.0]]), 0, 0)
    # factor = min(0.1/0.4, 1/1) = 0.25 for both joints: the delta (0.4, 1.0) becomes (0.1, 0.25)
    np.testing.assert_allclose(res.actions, [[0.1, 5.25]], atol=1e-12)
    clip = Enforcer(c2, "clip")
    clip.reset(np.array([0.0, 5.0]))
    np.testing.assert_allclose(clip.enforce(np.array([[0.4, 6.0]]), 0, 0).actions, [[0.1, 6.0]], atol=1e-12)


def test_reject_holds_last_safe_action_and_first_chunk_rules(c2: Contract) -> None:
    e = Enforcer(c2, "reject")
    with pytest.raises(NoSafeActionError):  # first chunk, no predecessor, no robot position: never a made-up pose
        e.enforce(np.array([[5.0, 5.0], [0.0, 5.0]]), 0, 0)
    assert e.last_action is None
    res = e.enforce(np.array([[5.0, 5.0], [0.0, 5.0]]), 0, 0, hold_target=np.array([5.0, 5.0]))
    assert res.held and res.hold_reason == "reject: bounds, velocity violation"
    np.testing.assert_array_equal(res.actions, [[1.0, 5.0], [1.0, 5.0]])  # the robot's position, clipped
    ok = e.enforce(np.array([[0.95, 5.5]]), 1, 2)
    assert not ok.held and ok.violations == []
    res = e.enforce(np.array([[0.0, 5.5]]), 2, 3)
    assert res.held
    np.testing.assert_array_equal(res.actions, [[0.95, 5.5]])


@pytest.mark.parametrize("mode", mode_names())
@pytest.mark.parametrize(
    "chunk, kind",
    [
        (np.zeros((3, 3)), "shape"),
        (np.zeros((0, 2)), "shape"),
        (np.zeros(2), "shape"),
        (np.zeros((1, 3, 2)), "shape"),
        ([[0.0, 1.0], [0.0]], "shape"),
        (np.zeros((3, 2), dtype=bool), "dtype"),
        (np.zeros((3, 2), dtype=complex), "dtype"),
        (np.array([["a", "b"]]), "dtype"),
        (np.array([[0.0, None]], dtype=object), "dtype"),
        (np.zeros((3, 2), dtype="datetime64[s]"), "dtype"),
    ],
)
def test_invalid_chunks_are_held(c2: Contract, mode: str, chunk, kind: str) -> None:
    e = Enforcer(c2, mode)
    with pytest.raises(NoSafeActionError):  # no predecessor yet and no robot position
        e.enforce(chunk, 0, 0)
    first = e.enforce(chunk, 0, 0, hold_target=c2.midpoint)  # no predecessor yet: the robot's position
    assert first.held and first.hold_reason.startswith(kind)
    assert [(v.kind, v.joint) for v in first.violations] == [(kind, -1)]
    assert first.actions.shape[1] == 2 and np.isfinite(first.actions).all()
    np.testing.assert_array_equal(first.actions[0], [0.0, 5.0])
    assert json.dumps([v.to_dict() for v in first.violations], allow_nan=False)
    e.enforce(np.array([[0.1, 5.0]] * 4), 1, 1)
    again = e.enforce(chunk, 2, 5)
    assert again.held and (again.actions == [0.1, 5.0]).all()
    arr = chunk if isinstance(chunk, np.ndarray) else None
    if arr is not None and arr.ndim == 2 and arr.shape[0] >= 1:
        assert again.actions.shape == (arr.shape[0], 2)  # the chunk's own horizon
    else:
        assert again.actions.shape == (4, 2)  # unusable horizon: the last valid chunk's


def test_dtype_rules(c2: Contract) -> None:
    for dt, out in [(np.float32, np.float32), (np.float16, np.float16), (np.int64, np.float64),
                    (np.uint8, np.float64), (np.float64, np.float64)]:
        res = Enforcer(c2, "clip").enforce(np.array([[3, 12], [0, 1]], dtype=dt), 0, 0)
        assert res.actions.dtype == out, dt
        check_hard_limits(c2, res.actions, np.empty((0, 2)))
    res = Enforcer(c2, "clip").enforce([[0.5, 1.0]], 0, 0)  # nested lists are accepted
    assert res.actions.dtype == np.float64 and not res.violations


def test_float32_output_never_rounds_past_a_bound() -> None:
    # 0.1 and 0.3 are not float32 values; the float32 nearest to 0.1 is above it.
    c = Contract(lower=[-0.1], upper=[0.1], max_delta=[0.3])
    assert float(np.float32(0.1)) > 0.1
    e = Enforcer(c, "clip")
    res = e.enforce(np.array([[0.5], [-0.5], [0.5]], dtype=np.float32), 0, 0)
    x = res.actions.astype(np.float64)
    assert res.actions.dtype == np.float32 and (x <= 0.1).all() and (x >= -0.1).all()
    assert (np.abs(np.diff(x[:, 0])) <= 0.3).all()
    pinned = Contract(lower=[0.1], upper=[0.1], max_delta=[1.0])  # no float32 satisfies it
    res = Enforcer(pinned, "clip").enforce(np.array([[0.5]], dtype=np.float32), 0, 0)
    assert res.actions.dtype == np.float64 and res.actions[0, 0] == 0.1


def test_jerk_is_detected_not_enforced() -> None:
    c = Contract(lower=[-10.0], upper=[10.0], max_delta=[5.0], max_jerk=[0.5])
    chunk = np.array([[0.0], [0.0], [0.0], [1.0], [1.0]])
    for mode in ("clip", "scale", "monitor"):
        res = Enforcer(c, mode).enforce(chunk, 0, 0)
        np.testing.assert_array_equal(res.actions, chunk)
        assert [(v.kind, v.index, v.value) for v in res.violations] == [
            ("jerk", 3, 1.0), ("jerk", 4, -2.0)]  # Δ³ at index 3: 1, at index 4: 1 - 3 = -2
    assert Enforcer(c, "reject").enforce(chunk, 0, 0, hold_target=chunk[0]).held


def test_acceleration_braking_before_a_bound() -> None:
    # Binary fractions, so that the raw deltas are exactly at the velocity limit (compliant).
    c = Contract(lower=[-2.0], upper=[2.0], max_delta=[0.125], max_accel=[1 / 64])
    for mode in ("clip", "scale"):
        e = Enforcer(c, mode)
        e.enforce(np.array([[0.0], [0.125]]), 0, 0)  # moving at full speed
        raw = (0.125 * np.arange(2, 40))[:, None]  # keeps going, crosses the bound at index 15
        res = e.enforce(raw, 1, 2)
        x = np.concatenate([[[0.0], [0.125]], res.actions])[:, 0]
        assert x.max() <= 2.0 and np.abs(np.diff(x)).max() <= 0.125
        assert np.abs(np.diff(x, n=2)).max() <= 1 / 64  # braked in time: no hard stop at the bound
        assert x[-1] == pytest.approx(2.0, abs=1e-9)
        # braking starts only when the envelope requires it (8 steps from full speed: ~0.5 units before)
        first = int(np.flatnonzero(res.modified)[0])
        assert 5 <= first <= 11 and not res.modified[:first].any()
        assert {v.kind for v in res.violations} == {"bounds"}  # raw itself never accelerates


def test_executed_steps_sets_the_carried_action(c2: Contract) -> None:
    e = Enforcer(c2, "clip", executed_steps=2)
    e.enforce(np.array([[0.0, 1.0], [0.05, 1.5], [0.1, 2.0]]), 0, 0)
    np.testing.assert_array_equal(e.last_action, [0.05, 1.5])
    e.reset()
    assert e.last_action is None
    e.reset(np.array([0.5, 2.0]))
    np.testing.assert_array_equal(e.last_action, [0.5, 2.0])
    held = e.hold_chunk(3, 2, np.float32)
    assert held.shape == (3, 2) and held.dtype == np.float32 and (held == [0.5, 2.0]).all()


def test_constructor_and_reset_validation(c2: Contract) -> None:
    with pytest.raises(ValueError, match="unknown enforcement mode"):
        Enforcer(c2, "warn")
    with pytest.raises(ValueError, match="executed_steps"):
        Enforcer(c2, "clip", executed_steps=0)
    with pytest.raises(ValueError, match="Contract"):
        Enforcer({"lower": [0]}, "clip")  # type: ignore[arg-type]
    e = Enforcer(c2)
    for bad in (np.array([0.0]), np.array([np.nan, 0.0]), np.array([True, False])):
        with pytest.raises(ValueError, match="reset"):
            e.reset(bad)
    with pytest.raises(ValueError, match="dim"):
        e.hold_chunk(2, 3, np.float64)


def test_out_of_bounds_predecessor_bounds_win(c2: Contract) -> None:
    e = Enforcer(c2, "clip")
    e.reset(np.array([3.0, 5.0]))  # the robot reports a state outside the contract
    res = e.enforce(np.array([[0.0, 5.0]]), 0, 0)
    assert res.actions[0, 0] == 1.0  # the re-clip: bounds beat the velocity limit here


def test_public_constants() -> None:
    assert mode_names() == ("monitor", "clip", "scale", "reject")
    assert KINDS == ("bounds", "velocity", "acceleration", "jerk", "non_finite", "shape", "dtype")


@pytest.mark.parametrize("mode", ["clip", "scale"])
@pytest.mark.parametrize("dim", [1, 5])  # clip: scalar per-joint path and per-step numpy path
def test_step_exactly_at_the_limit_after_a_correction_is_kept(mode: str, dim: int) -> None:
    c = Contract.box(-1.0, 1.0, 0.125, dim=dim)
    e = Enforcer(c, mode)
    e.reset(np.ones(dim))
    res = e.enforce(np.array([[5.0] * dim, [0.875] * dim, [0.75] * dim]), 0, 0)
    # step 0 is clipped to the bound; step 1 is exactly max_delta below the enforced step 0: kept as is
    np.testing.assert_array_equal(res.actions, [[1.0] * dim, [0.875] * dim, [0.75] * dim])
    assert res.modified.tolist() == [True, False, False]


@PROPS
@given(seed=st.integers(0, 2**32 - 1))
def test_violation_records_match_a_brute_force_scan(seed: int) -> None:
    contract, chunks, K = random_case(seed, accel=True)
    contract = Contract(lower=contract.lower, upper=contract.upper, max_delta=contract.max_delta,
                        max_accel=contract.max_accel, max_jerk=contract.max_accel * 2)
    _, results = run(contract, "monitor", chunks, K)
    lims = {1: contract.max_delta, 2: contract.max_accel, 3: contract.max_jerk}
    names = {1: "velocity", 2: "acceleration", 3: "jerk"}
    step = 0
    for ci, (raw, res, pred) in enumerate(zip(chunks, results, executed_stream(results, K), strict=True)):
        seq = [*pred, *raw]  # monitor mode: the carried history is the executed raw actions
        k = len(pred)
        expected = []
        for t in range(len(raw)):
            for j in range(contract.dim):
                a = raw[t, j]
                if a < contract.lower[j]:
                    expected.append((t, j, "bounds", a, contract.lower[j], contract.lower[j] - a))
                if a > contract.upper[j]:
                    expected.append((t, j, "bounds", a, contract.upper[j], a - contract.upper[j]))
                for n in (1, 2, 3):
                    i = k + t
                    if i - n < 0:
                        continue
                    w = [seq[i - m][j] for m in range(n + 1)]  # a_t, a_{t-1}, ...
                    dn = (w[0] - w[1] if n == 1 else w[0] - 2 * w[1] + w[2] if n == 2
                          else w[0] - 3 * w[1] + 3 * w[2] - w[3])
                    if abs(dn) - lims[n][j] > 1e-9:
                        expected.append((t, j, names[n], dn, lims[n][j], abs(dn) - lims[n][j]))
        got = [(v.index, v.joint, v.kind, v.value, v.limit, v.magnitude) for v in res.violations
               if not (v.kind != "bounds" and abs(v.magnitude) <= 1e-9)]  # borderline rounding cases
        assert [g[:3] for g in got] == [e[:3] for e in expected]
        np.testing.assert_allclose([g[3:] for g in got], [e[3:] for e in expected], rtol=1e-9, atol=1e-9)
        assert all(v.step == step + v.index and v.chunk == ci for v in res.violations)
        step += len(raw) if K is None else min(K, len(raw))


def test_the_mode_registry_refuses_what_the_enforcer_could_not_run() -> None:
    class Clip2(Mode):
        name = "clip"  # a built-in name, another class

        def correct(self, raw, hist, lim):
            return raw

    with pytest.raises(ValueError, match="registered already"):
        register_mode(Clip2)
    assert type(get_mode("clip")).__name__ == "ClipMode"

    class NoCorrect(Mode):
        name = "no_correct"  # changes actions, does not hold, says nothing about how: refused

    class HoldsButRecords(Mode):
        name = "holds_but_records"
        changes_actions = False
        holds_on_violation = True

    class BadName(Mode):
        name = "Bad Name"
        holds_on_violation = True

    for cls in (NoCorrect, HoldsButRecords, BadName, int):
        with pytest.raises(TypeError):
            register_mode(cls)  # type: ignore[arg-type]
    assert mode_names() == ("monitor", "clip", "scale", "reject")
    with pytest.raises(ValueError, match="built-in"):
        unregister_mode("clip")
    choices = r"unknown enforcement mode .*; choose one of monitor, clip, scale, reject$"
    for bad in ("warn", "", "CLIP", None, ["clip"]):
        with pytest.raises(ValueError, match=choices):
            check_mode(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown enforcement mode"):
        unregister_mode("warn")


def test_the_mode_names_come_without_numpy() -> None:
    # The CLI offers --mode choices and the service config checks them without importing the guard core.
    import subprocess
    import sys

    code = ("import json, sys\nfrom safecontract.proxy.enforcement.modes import check_mode, mode_names\n"
            "check_mode('clip')\nprint(json.dumps([mode_names(), 'numpy' in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert json.loads(out.strip().splitlines()[-1]) == [["monitor", "clip", "scale", "reject"], False]
