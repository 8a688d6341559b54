"""The compiled kernels (numba) against their numpy references: same guard outputs, on any input.

Enforcement, violation records, p-values, soft-tier counts and every alarm statistic must be
equal exactly; monitor values to the tolerance the streaming == offline tests use (their float sums
add in another order). Plus: the kernels compile for one signature only (no compile on the hot
path), a guard never waits for a compile unless asked to, and the backend switch behaves.
"""

from __future__ import annotations

import copy
import importlib
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safecontract.proxy import jit
from safecontract.proxy.contract.conformal import ConformalScorer
from safecontract.proxy.enforcement.enforcer import Enforcer
from safecontract.proxy.enforcement.modes import mode_names
from safecontract.proxy.guard import SafetyGuard, calibrate_contract
from safecontract.proxy.monitors.action_stream import ALL_METRICS, MonitorConfig, StreamingMonitors, episode_metrics


def _helpers(name: str):
    """The case generators of a sibling test module (loaded by path: tests/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"_kernel_helpers_{name}", Path(__file__).with_name(f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


random_case = _helpers("test_enforce").random_case
_monitor_helpers = _helpers("test_monitors")
_assert_same, _stream = _monitor_helpers._assert_same, _monitor_helpers._stream

PROPS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: the modes the equivalence tests run (each declared by the compiled kernel: checked below)
MODES = mode_names()
TIMING = ("guard_us", "observe_us")


@pytest.fixture(scope="module", autouse=True)
def kernels() -> None:
    """Load the kernels once (they are a pinned dependency: a missing numba fails here, loudly)."""
    jit.select("numba")


def _demos(n: int = 16, length: int = 160, dim: int = 3, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.normal(0, 0.01, size=(length, dim)), axis=0) + rng.normal(0, 0.1, size=dim)
            for _ in range(n)]


@pytest.fixture(scope="module")
def contract():
    return calibrate_contract(_demos(), name="kernels")[0]


# ------------------------------------------------------------------------------------------- enforcement
def _enforce_both(contract, mode: str, chunks, k, **kw) -> None:
    ref = Enforcer(contract, mode, executed_steps=k, backend="numpy", **kw)
    fast = Enforcer(contract, mode, executed_steps=k, backend="numba", **kw)
    step = 0
    robot = contract.midpoint  # the robot's position, for a hold before any executed action
    for i, ch in enumerate(chunks):
        a, b = ref.enforce(ch, i, step, hold_target=robot), fast.enforce(ch, i, step, hold_target=robot)
        assert a.actions.dtype == b.actions.dtype
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.violations == b.violations          # every column, exactly
        np.testing.assert_array_equal(a.modified, b.modified)
        assert (a.held, a.hold_reason) == (b.held, b.hold_reason)
        if b.max_correction is not None and not b.held:
            assert b.max_correction == float(np.abs(b.actions - np.asarray(ch, dtype=np.float64)).max())
        if b.n_modified is not None:
            assert b.n_modified == int(np.count_nonzero(b.modified))
        step += len(ch) if k is None else min(k, len(ch))
        # the carried state after every chunk (the compiled path updates it on its own)
        assert fast._hist.dtype == ref._hist.dtype == np.float64 and fast._hist.shape == ref._hist.shape
        np.testing.assert_array_equal(ref._hist, fast._hist)


@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(MODES), accel=st.booleans(),
       dtype=st.sampled_from([np.float64, np.float32, np.float16, np.int64]))
def test_compiled_enforcement_equals_the_numpy_reference(seed: int, mode: str, accel: bool, dtype) -> None:
    contract, chunks, k = random_case(seed, accel=accel, dtype=dtype, max_dim=8)
    if seed % 5 == 0:  # a jerk limit (detected, never enforced) and NaN / Inf chunks
        contract = type(contract).box(contract.lower, contract.upper, contract.max_delta,
                                      max_accel=contract.max_accel, max_jerk=np.full(contract.dim, 0.05))
        if dtype != np.int64:
            chunks = [c.copy() for c in chunks]
            chunks[-1][0, 0] = np.nan if seed % 2 else np.inf
    _enforce_both(contract, mode, chunks, k)


def test_the_equivalence_tests_cover_every_declared_mode() -> None:
    # The compiled enforcement kernel declares the modes it computes (numba_kernels.COMPUTES, built from its
    # MODE_CODES); each must be a registered mode, and the equivalence tests run every one of them.
    declared = set(jit.kernels().MODE_CODES)
    assert declared == {m for m in mode_names() if jit.computes("mode", m)}
    assert declared <= set(MODES)
    assert {"monitor", "clip", "scale", "reject"} <= declared
    assert not jit.computes("mode", "no_such_mode")


def test_compiled_enforcement_after_a_reset_with_the_robot_state(contract) -> None:
    rng = np.random.default_rng(3)
    chunks = [contract.soft.lower + rng.uniform(-1, 2, size=(12, contract.dim)) * contract.max_delta
              for _ in range(4)]
    for mode in ("clip", "scale"):
        ref = Enforcer(contract, mode, backend="numpy")
        fast = Enforcer(contract, mode, backend="numba")
        for e in (ref, fast):
            e.reset(contract.upper + 1.0)   # an out-of-bounds robot state: bounds win
        for i, ch in enumerate(chunks):
            np.testing.assert_array_equal(ref.enforce(ch, i).actions, fast.enforce(ch, i).actions)


def test_compiled_records_are_columns_of_their_own(contract) -> None:
    # The kernel's records come out as one block per chunk (its buffers are reused): a table keeps
    # its records after later chunks, and its columns have the dtypes and values of the numpy path's.
    rng = np.random.default_rng(5)
    chunks = [contract.soft.lower + rng.uniform(-2, 3, size=(9, contract.dim)) * contract.max_delta
              for _ in range(3)]
    ref, fast = Enforcer(contract, "clip", backend="numpy"), Enforcer(contract, "clip", backend="numba")
    tables = []
    for i, ch in enumerate(chunks):
        a, b = ref.enforce(ch, i, 9 * i), fast.enforce(ch, i, 9 * i)
        assert len(b.violations) > 0 and b.violations.counts() == a.violations.counts()
        tables.append((a.violations, b.violations))
    for a, b in tables:
        for name in ("step", "chunk", "index", "joint", "kind", "value", "limit", "magnitude"):
            col_a, col_b = getattr(a, name), getattr(b, name)
            assert col_b.dtype == col_a.dtype and col_b.shape == (len(b),), name
            np.testing.assert_array_equal(col_a, col_b)
        assert b.to_dicts() == a.to_dicts() and list(b) == list(a) and b[1:3] == a[1:3]
        for n in (0, 1, len(b) - 1, len(b), len(b) + 5):  # the kernel's tables head / convert from their block
            assert b.head(n) == a.head(n) and b.head(n).to_dicts() == a.head(n).to_dicts() == a.to_dicts()[:n]
            assert b.to_dicts(n) == a.to_dicts(n) == a.to_dicts()[:n] and b.head(n).counts() == a.head(n).counts()
        assert copy.deepcopy(b) == a  # (slots state: the block, or the columns once made)


# ------------------------------------------------------------------------------------------- monitors
@settings(max_examples=150, deadline=None)
@given(_stream(), st.integers(0, 2**16))
def test_compiled_streaming_monitors_equal_offline_and_numpy_on_any_chunking(case, switch_seed: int) -> None:
    a, cuts, cfg = case
    d = a.shape[1]
    fast = StreamingMonitors(cfg, d, backend="numba")
    ref = StreamingMonitors(cfg, d, backend="numpy")
    mixed = StreamingMonitors(cfg, d, backend="numba")  # numpy and compiled alternate on one state
    rng = np.random.default_rng(switch_seed)
    for lo, hi in zip([0, *cuts], [*cuts, a.shape[0]], strict=True):
        fast.update(a[lo:hi])
        ref.update(a[lo:hi])
        mixed.backend = "numpy" if rng.random() < 0.4 else "numba"
        mixed.update(a[lo:hi])
    offline = episode_metrics(a, cfg)
    for sm in (fast, mixed):
        _assert_same(offline, sm.values())
        assert sm._tail.shape[0] <= cfg.history
    got, want = fast.values(), ref.values()
    for name in ALL_METRICS:   # the compiled path against the numpy streaming path: tighter
        assert got[name] == pytest.approx(want[name], rel=1e-9, abs=1e-12), name


@pytest.mark.parametrize("chunk", [1, 7, 50, 600])
def test_compiled_spectral_monitors_stay_exact_over_a_long_episode(chunk: int) -> None:
    # The sliding DFT restarts every RESTART windows: drift never accumulates over an episode.
    rng = np.random.default_rng(chunk)
    cfg = MonitorConfig.for_task("aloha")
    a = 2.0 + np.cumsum(rng.normal(scale=0.01, size=(1200, 14)), axis=0)
    a[300:420, 3] = a[299, 3]           # a joint held still, then moving again
    sm = StreamingMonitors(cfg, 14, backend="numba")
    for i in range(0, a.shape[0], chunk):
        sm.update(a[i:i + chunk])
    _assert_same(episode_metrics(a, cfg), sm.values())


#: The monitor families whose compiled kernels the tests above compare with their numpy references.
MONITOR_EQUIVALENCE_TESTED = {"action_stream"}


def test_every_declared_monitor_kernel_has_an_equivalence_test() -> None:
    # A kernel module that declares a family in COMPUTES must come with its equivalence test here.
    modules = [importlib.import_module(f"safecontract.proxy.{module}") for module in jit.KERNEL_MODULES]
    declared = {name for module in modules for name in getattr(module, "COMPUTES", {}).get("monitor", ())}
    assert declared == MONITOR_EQUIVALENCE_TESTED
    assert all(jit.computes("monitor", name) for name in declared)


# ------------------------------------------------------------------------------------------- the guard
def _same_reports(ra, rb) -> None:
    da, db = ra.to_dict(), rb.to_dict()
    for key in TIMING:
        da.pop(key)
        db.pop(key)
    ma, mb = da.pop("monitors"), db.pop("monitors")
    assert da == db
    assert ra.violations == rb.violations
    assert set(ma) == set(mb)
    for name, v in ma.items():
        assert mb[name] == pytest.approx(v, rel=1e-9, abs=1e-12), name


@PROPS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(MODES), noise=st.sampled_from([0.0, 0.01, 0.05, 1.0]),
       k=st.sampled_from([None, 1, 3]), dtype=st.sampled_from([np.float64, np.float32]))
def test_compiled_guard_step_equals_the_numpy_guard(contract, seed: int, mode: str, noise: float, k, dtype) -> None:
    rng = np.random.default_rng(seed)
    demo = _demos(seed=seed % 7 + 1)[0]
    ga = SafetyGuard(contract, mode, executed_steps=k, backend="numpy")
    gb = SafetyGuard(contract, mode, executed_steps=k, backend="numba")
    pos = 0
    for _ in range(int(rng.integers(1, 10))):
        h = int(rng.integers(1, 14))
        ch = demo[pos:pos + h] if pos + h <= demo.shape[0] else demo[-h:]
        ch = (ch + rng.normal(0, noise, size=ch.shape)).astype(dtype)
        if rng.random() < 0.05:
            ch[0, 0] = np.nan
        if rng.random() < 0.1:
            ch = np.asfortranarray(ch)   # a layout the compiled fast path copies first
        if rng.random() < 0.2:
            ch.setflags(write=False)     # as decoded from the wire
        pos += h
        ea, ra = ga.step(ch, current_state=demo[0])
        eb, rb = gb.step(ch, current_state=demo[0])
        np.testing.assert_array_equal(ea, eb)
        _same_reports(ra, rb)
    sa, sb = ga.summary(), gb.summary()
    ma, mb = sa.pop("monitors"), sb.pop("monitors")
    assert sa == sb and set(ma) == set(mb)
    ea_, eb_ = ga._detectors.episode, gb._detectors.episode
    assert (ea_.alarm_steps, ea_.n_steps, ea_._run) == (eb_.alarm_steps, eb_.n_steps, eb_._run)
    assert (ga._detectors.llr.alarm_steps, ga._detectors.paper.alarm_steps) == (
        gb._detectors.llr.alarm_steps, gb._detectors.paper.alarm_steps)


def test_the_fast_path_takes_plain_and_wire_chunks_and_leaves_the_rest_to_enforce(contract) -> None:
    # Enforcer.enforce_fast is what SafetyGuard.enforce_chunk takes for float64 chunks: it must take
    # the chunks a proxy sees (read-only views of a wire frame too), give what enforce gives, and
    # decline (changing nothing) whatever enforce alone handles.
    rng = np.random.default_rng(3)
    demo = _demos(seed=3)[0]
    fast, ref = Enforcer(contract, "clip", backend="numba"), Enforcer(contract, "clip", backend="numba")
    for i in range(8):
        ch = demo[8 * i:8 * i + 8] + rng.normal(0, 0.05, size=(8, contract.dim))
        if i % 4 >= 2:
            ch = ch.astype(np.float32)   # what openpi policies send
        if i % 2:
            ch.setflags(write=False)
        got = fast.enforce_fast(ch, i + 1, 8 * i)
        want = ref.enforce(ch, i + 1, 8 * i)
        assert got is not None, i
        actions, raw, table, counts, n_modified, worst = got
        assert actions.dtype == want.actions.dtype == ch.dtype
        np.testing.assert_array_equal(actions, want.actions)
        np.testing.assert_array_equal(raw, ch.astype(np.float64))
        assert table == want.violations and counts == want.violations.counts() and len(table) > 0
        assert (n_modified, worst) == (int(np.count_nonzero(want.modified)), want.max_correction)
    hist = fast.last_action
    bad = demo[:8].copy()
    bad[2, 1] = np.nan
    for declined in (bad, np.round(demo[:8] * 100).astype(np.int64), demo[:8].astype(np.float16), demo[:8, :2],
                     demo[:0]):
        assert fast.enforce_fast(declined, 9, 64) is None
        np.testing.assert_array_equal(fast.last_action, hist)   # nothing changed
    assert Enforcer(contract, "reject", backend="numba").enforce_fast(demo[:8], 1, 0) is None
    assert Enforcer(contract, "clip", backend="numpy").enforce_fast(demo[:8], 1, 0) is None


def test_compiled_alarms_fire_on_the_same_steps(contract) -> None:
    # A sustained fault: all three statistics alarm, several times, on the same steps.
    ga = SafetyGuard(contract, "monitor", backend="numpy")
    gb = SafetyGuard(contract, "monitor", backend="numba")
    rng = np.random.default_rng(11)
    demo = _demos(seed=5)[0]
    for i in range(12):
        ch = demo[10 * i:10 * i + 10] + rng.normal(0, 0.2 if i >= 3 else 0.0, size=(10, contract.dim))
        _same_reports(ga.step(ch)[1], gb.step(ch)[1])
    ep = gb._detectors.episode
    assert ep.n_alarms >= 2 and ep.alarm_steps == ga._detectors.episode.alarm_steps
    assert gb._detectors.llr.n_alarms >= 1


@pytest.fixture(scope="module")
def contract2():
    return calibrate_contract(_demos(dim=2, seed=4), name="p")[0]


@PROPS
@given(seed=st.integers(0, 2**32 - 1), stored=st.integers(2, 40), ties=st.booleans())
def test_compiled_p_values_equal_the_scorer_with_ties_and_subsampled_scores(contract2, seed: int, stored: int,
                                                                             ties: bool) -> None:
    rng = np.random.default_rng(seed)
    dim = 2
    scores = rng.integers(0, 6, size=200).astype(float) if ties else rng.exponential(size=200)
    full = ConformalScorer(np.zeros(dim), np.ones(dim), scores)
    scorer = ConformalScorer.from_dict(full.to_dict(max_scores=stored))   # ranks of a subsample
    contract = contract2
    soft = type(contract.soft)(contract.soft.lower, contract.soft.upper, contract.soft.max_delta,
                               contract.soft.max_accel, alpha=0.05, scorer=scorer)
    contract = type(contract)(lower=contract.lower, upper=contract.upper, max_delta=contract.max_delta,
                              max_accel=contract.max_accel, soft=soft)   # no alarm calibration: per-frame detectors
    # Actions whose score is exactly a calibration score (ties), and in between.
    picks = rng.choice(scorer.cal_scores, size=20)
    acts = np.zeros((20, dim))
    acts[:, 0] = picks * np.where(rng.random(20) < 0.5, 1.0, -1.0)
    acts[::3, 0] += rng.normal(0, 0.3, size=acts[::3, 0].shape)
    gb = SafetyGuard(contract, "monitor", backend="numba")
    _, rb = gb.step(acts)
    assert rb.p_values == scorer.p_values(acts).tolist()


def test_guards_of_one_contract_share_its_tables_and_still_observe_on_their_own(contract) -> None:
    # A proxy holds a guard per robot session: one copy of the contract's calibration tables serves
    # them all (the kernel only reads them), loaded from the same file or not, while each guard's
    # statistics stay its own; tables of another contract are never mixed in; unused ones are freed.
    import gc
    import weakref

    from safecontract.proxy.alarm.observer import compiled_observer
    from safecontract.proxy.contract.model import Contract

    same = Contract.from_dict(json.loads(json.dumps(contract.to_dict())))   # equal, another object
    other = calibrate_contract(_demos(seed=9), name="other")[0]
    demo_a, demo_b = _demos(seed=2)[0], _demos(seed=3)[0] + 0.05
    shared = [SafetyGuard(c, "clip", backend="numba") for c in (contract, same, other)]
    alone = [SafetyGuard(c, "clip", backend="numpy") for c in (contract, same, other)]
    for i in range(10):   # interleaved, as a proxy's sessions are
        for g_fast, g_ref, demo in zip(shared, alone, (demo_a, demo_b, demo_a), strict=True):
            ch = demo[12 * i:12 * i + 12]
            _same_reports(g_ref.step(ch)[1], g_fast.step(ch)[1])
    obs = [compiled_observer(g) for g in shared]
    assert obs[0].tables is obs[1].tables and obs[0].cal is obs[1].cal
    assert obs[2].tables is not obs[0].tables
    assert obs[0].detectors is not obs[1].detectors   # the statistics are per guard
    held = weakref.ref(obs[2].tables)
    del obs, shared, g_fast   # (the loop variable holds the last guard)
    gc.collect()
    assert held() is None


# ------------------------------------------------------------------------------------------- compilation
def test_kernels_compile_for_one_signature_only(contract) -> None:
    # Inputs of every kind go through the same signatures: no compile ever happens on the hot path.
    g = SafetyGuard(contract, "clip", backend="numba", executed_steps=5)
    rng = np.random.default_rng(0)
    base = _demos(seed=2)[0][:12]
    variants = [base, base.astype(np.float32), np.round(base * 100).astype(np.int64), base[::-1].T.T,
                np.asfortranarray(base), base[:, :]]
    ro = base.copy()
    ro.setflags(write=False)
    variants.append(ro)
    for v in variants:
        g.step(v + rng.normal(0, 0.05, size=v.shape).astype(v.dtype) if v.dtype.kind == "f" else v)
    ns = jit.kernels()
    for name in ("enforce_kernel", "monitors_kernel", "observe_kernel"):
        assert len(getattr(ns, name).signatures) == 1, name


def test_backend_names_are_checked() -> None:
    with pytest.raises(ValueError, match="unknown guard backend"):
        SafetyGuard(None, "monitor", backend="cuda")
    with pytest.raises(ValueError, match="unknown guard backend"):
        Enforcer(calibrate_contract(_demos(n=6), name="b")[0], backend="fast")
    assert jit.warm_up()["backend"] == "numba" and jit.ready()


def _run(code: str, **env: str) -> dict:
    import os

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, **env})
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_an_auto_guard_never_waits_for_the_compiler() -> None:
    # A slow compile (simulated) runs in the background; the first chunks take the numpy path.
    code = """
import json, time, numpy as np
from safecontract.proxy import jit
real = jit._load
def slow():
    time.sleep(0.5)
    real()
jit._load = slow
from safecontract.proxy import Contract, SafetyGuard
c = Contract.box(-np.ones(2), np.ones(2), 0.5)
t0 = time.perf_counter()
g = SafetyGuard(c, "clip")
_, r = g.step(np.zeros((10, 2)))
first = time.perf_counter() - t0
ready_then = jit.ready()
w = jit.warm_up()
print(json.dumps({"first": first, "ready_then": ready_then, "ready": jit.ready(), "backend": w["backend"]}))
"""
    got = _run(code)
    assert got["first"] < 0.4 and not got["ready_then"]
    assert got["ready"] and got["backend"] == "numba"


def test_an_auto_guard_never_compiles_implicitly(tmp_path) -> None:
    # Nothing in numba's cache (a fresh one): auto stays numpy and starts no compiler; asked to, it does.
    code = """
import json, numpy as np
from safecontract.proxy import Contract, SafetyGuard, jit
g = SafetyGuard(Contract.box(-np.ones(2), np.ones(2), 0.5), "clip")
g.step(np.zeros((4, 2)))
idle = jit._thread is None and not jit.ready() and not jit.cached()
jit._load = jit._done.set   # (no real compile in this test)
jit.request(compile_=True)
print(json.dumps({"idle": idle, "started": jit._thread is not None}))
"""
    got = _run(code, NUMBA_CACHE_DIR=str(tmp_path))
    assert got == {"idle": True, "started": True}


def test_the_switch_off_means_numpy_and_numba_is_never_imported() -> None:
    code = """
import json, sys, numpy as np
from safecontract.proxy import Contract, SafetyGuard, jit
g = SafetyGuard(Contract.box(-np.ones(2), np.ones(2), 0.5), "clip")
g.step(np.zeros((4, 2)))
try:
    SafetyGuard(None, "monitor", backend="numba")
    err = None
except ValueError as e:
    err = str(e)
print(json.dumps({"numba": "numba" in sys.modules, "available": jit.available(), "err": err}))
"""
    got = _run(code, SAFECONTRACT_JIT="0")
    assert not got["numba"] and not got["available"]
    assert "SAFECONTRACT_JIT" in got["err"]


def test_json_of_a_compiled_guard_report_is_strict(contract) -> None:
    g = SafetyGuard(contract, "clip", backend="numba")
    _, r = g.step(np.full((6, contract.dim), math.inf), current_state=contract.soft.lower)
    assert r.held and r.violations[0].kind == "non_finite"
    _, r = g.step(np.tile(contract.upper + 1.0, (6, 1)))
    json.dumps(r.to_dict(), allow_nan=False)
    first = r.to_dict()["violations"][0]
    assert r.violations and all(type(v) in (int, float, str) or v is None for v in first.values())
