"""Guard-core benchmark: SafetyGuard.step against a per-step loop, calibration and monitor selection (medians).

    python -m safecontract.bench guard [--quick]

The step workload: random-walk demonstrations (50 episodes of cumsum(N(0, 0.01)), 400 x 14),
``SafetyGuard.from_demos(demos)`` with defaults, and chunks (50, 14) that follow a demonstration
(chunk i of an episode = steps 50i..50i+49 of it), with N(0, 0.02) noise added (``violating``: the
noise breaks the hard velocity / acceleration limits many times per chunk) or without (``clean``).
One guard episode per demonstration (reset between them, outside the timing); the subjects take
turns episode by episode, so they see the same machine load. The baseline is a plain per-step loop
doing a fraction of the guard's work per action (clip, velocity clamp, re-clip, a conformal
p-value, a CUSUM, a stall run and a jerk). ``[numpy]`` is the reference path, ``[numba]`` the
compiled kernels (``safecontract.proxy.jit``); the process rows time the CLI's start and the
kernels' first load in fresh processes (cold: an empty numba cache, i.e. a compile; warm: a load).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from safecontract.bench._timing import fmt_us, print_table, time_calls


def walk_demos(n_episodes: int = 50, length: int = 400, dim: int = 14, seed: int = 0) -> list[np.ndarray]:
    """The step workload's demonstrations: cumsum(N(0, 0.01)), (length, dim) each."""
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.normal(0, 0.01, size=(length, dim)), axis=0) for _ in range(n_episodes)]


def demo_chunks(demos: list[np.ndarray], horizon: int, noise: float, seed: int) -> list[list[np.ndarray]]:
    """Per demonstration, its consecutive (horizon, D) slices plus N(0, noise) (one guard episode each)."""
    rng = np.random.default_rng(seed)
    out = []
    for ep in demos:
        chunks = [ep[s:s + horizon] for s in range(0, ep.shape[0] - horizon + 1, horizon)]
        out.append([c + rng.normal(0, noise, size=c.shape) if noise else c.copy() for c in chunks])
    return out


class PerStepLoop:
    """The baseline: a plain per-action loop (what "no kernels at all" costs for a fraction of the work)."""

    def __init__(self, guard: object) -> None:
        contract = guard.contract  # type: ignore[attr-defined]
        self.lo, self.hi, self.v = contract.lower, contract.upper, contract.max_delta
        self.scorer = guard.scorer  # type: ignore[attr-defined]
        self.tau = float(contract.metadata["monitors"]["stall_threshold"])
        self.reset()

    def reset(self) -> None:
        self.prev: np.ndarray | None = None
        self.raw: list[np.ndarray] = []
        self.s = 0.0
        self.run = 0

    def step(self, chunk: np.ndarray) -> np.ndarray:
        out = np.empty_like(chunk)
        for t, a in enumerate(chunk):
            x = np.clip(a, self.lo, self.hi)
            if self.prev is not None:
                x = np.clip(np.clip(x, self.prev - self.v, self.prev + self.v), self.lo, self.hi)
            out[t] = self.prev = x
            p = float(self.scorer.p_values(a)[0])
            self.s = max(0.0, self.s + float(p < 0.05) - 0.05)
            if self.raw:
                self.run = self.run + 1 if float(np.linalg.norm(a - self.raw[-1])) < self.tau else 0
            if len(self.raw) >= 3:
                _ = float(np.abs(a - 3 * self.raw[-1] + 3 * self.raw[-2] - self.raw[-3]).max())
            self.raw = [*self.raw[-2:], a]
        return out


def _make_guard(demos: list[np.ndarray], backend: str):
    from safecontract.proxy import SafetyGuard

    try:
        return SafetyGuard.from_demos(demos, backend=backend)
    except TypeError:  # a guard without backends (an older tree): the numpy path
        return SafetyGuard.from_demos(demos) if backend == "numpy" else None


def _interleaved(episodes: list[list[np.ndarray]], subjects: dict[str, tuple[Callable[[], None], Callable]],
                 n_calls: int) -> dict[str, np.ndarray]:
    """Per-call seconds of every subject over the same episodes: each episode is run by one subject
    after the other (reset first, not timed), so all see the same machine load over the run while
    none runs in the caches another just filled."""
    times: dict[str, list[float]] = {k: [] for k in subjects}
    done = 0
    while done < n_calls:
        for chunks in episodes:
            for key, (reset, call) in subjects.items():
                reset()
                for c in chunks:
                    t0 = time.perf_counter()
                    call(c)
                    times[key].append(time.perf_counter() - t0)
            done += len(chunks)
            if done >= n_calls:
                break
    return {k: np.asarray(v[:n_calls]) for k, v in times.items()}


def bench_step(n_calls: int, backends: tuple[str, ...]) -> tuple[list[list[str]], dict]:
    """Rows of the per-step loop vs SafetyGuard (step, enforce_chunk, observe) on both workloads."""
    demos = walk_demos()
    rows: list[list[str]] = []
    medians: dict = {}
    for name, noise in (("violating", 0.02), ("clean", 0.0)):
        episodes = demo_chunks(demos, 50, noise, seed=1)
        steppers = {b: _make_guard(demos, b) for b in backends}
        steppers = {b: g for b, g in steppers.items() if g is not None}
        base = PerStepLoop(next(iter(steppers.values())))
        subjects: dict[str, tuple[Callable[[], None], Callable]] = {"loop": (base.reset, base.step)}
        for b, g in steppers.items():
            subjects[f"step [{b}]"] = (g.reset, g.step)
        _interleaved(episodes[:1], subjects, 8)  # warm-up
        t = _interleaved(episodes, subjects, n_calls)
        # enforce_chunk alone (what the proxy does before it answers) and the observe half, on own guards
        enforcers = {b: _make_guard(demos, b) for b in steppers}
        reports: dict[str, list] = {b: [] for b in steppers}
        subjects_e: dict[str, tuple[Callable[[], None], Callable]] = {}
        for b, g in enforcers.items():
            def enforce_only(c: np.ndarray, g=g) -> None:
                g.enforce_chunk(c)
                g._unobserved = None  # observe runs after the send; here it is dropped
            subjects_e[f"enforce_chunk [{b}]"] = (g.reset, enforce_only)
            splitter = steppers[b]

            def split(c: np.ndarray, g=splitter, out=reports[b]) -> None:
                _, r = g.enforce_chunk(c)
                out.append(g.observe(r))
            subjects_e[f"observe [{b}]"] = (splitter.reset, split)
        _interleaved(episodes[:1], subjects_e, 8)
        for rs in reports.values():
            rs.clear()
        t.update(_interleaved(episodes, subjects_e, n_calls))
        loop_med = float(np.median(t["loop"]))
        medians[(name, "loop")] = loop_med
        rows.append([name, "per-step loop (baseline)", fmt_us(loop_med), fmt_us(float(np.percentile(t["loop"], 99))),
                     "1.0x", str(t["loop"].size)])
        for b in steppers:
            for label in (f"step [{b}]", f"enforce_chunk [{b}]"):
                med = float(np.median(t[label]))
                medians[(name, label)] = med
                rows.append([name, f"SafetyGuard.{label}", fmt_us(med), fmt_us(float(np.percentile(t[label], 99))),
                             f"{loop_med / med:.1f}x", str(t[label].size)])
            obs = np.array([r.observe_us for r in reports[b]]) * 1e-6
            viol = np.mean([len(r.violations) for r in reports[b]])
            medians[(name, f"observe [{b}]")] = float(np.median(obs))
            rows.append([name, f"observe [{b}] (violations/chunk {viol:.0f})", fmt_us(float(np.median(obs))),
                         fmt_us(float(np.percentile(obs, 99))), "", str(obs.size)])
    return rows, medians


def first_call_rows() -> list[list[str]]:
    """Fresh processes: the CLI's start, and the guard's first chunk with a cold and a warm kernel cache."""
    import tempfile

    rows = []
    env = dict(os.environ)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "safecontract", "--help"], check=True, capture_output=True, env=env)
    rows.append(["process", "safecontract --help (CLI start)", fmt_us(time.perf_counter() - t0), "", "", "1"])
    code = ("import time, json; t0 = time.perf_counter(); from safecontract.proxy import jit; "
            "w = jit.warm_up(); print(json.dumps({'total': time.perf_counter() - t0, **w}))")
    with tempfile.TemporaryDirectory() as cache:
        env["NUMBA_CACHE_DIR"] = cache
        for label in ("cold cache (compile)", "warm cache (load)"):
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False)
            if r.returncode != 0:
                why = r.stderr.strip().splitlines()[-1][:60]
                rows.append(["process", f"jit.warm_up, {label}", "n/a", "", why, "1"])
                break
            import json

            w = json.loads(r.stdout.strip().splitlines()[-1])
            rows.append(["process", f"jit.warm_up, {label}", fmt_us(w["total"]), "",
                         f"backend {w.get('backend')}", "1"])
    return rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m safecontract.bench guard", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--only-step", action="store_true", help="only the step table")
    ap.add_argument("--calls", type=int, default=None, metavar="N",
                    help="timed chunks per subject and workload (default 1000, 200 with --quick); more calls "
                         "spread the medians over a longer stretch of a machine whose speed drifts")
    args = ap.parse_args(argv)
    n = args.calls if args.calls is not None else 200 if args.quick else 1000
    if n < 1:
        ap.error("--calls must be at least 1")

    try:
        from safecontract.proxy import jit

        backends: tuple[str, ...] = ("numpy", "numba") if jit.available() else ("numpy",)
    except ImportError:
        backends = ("numpy",)
    rows, _ = bench_step(n, backends)
    if not args.only_step:
        rows += first_call_rows() if len(backends) > 1 else []
    print_table(
        f"SafetyGuard on (50, 14) chunks, step workloads ({platform.processor() or platform.machine()}, "
        f"numpy {np.__version__})",
        ["workload", "case", "median", "p99", "vs loop", "n"], rows)
    if args.only_step:
        return 0

    from safecontract.proxy.contract.calibrate import (
        calibrate,  # the function (the package attribute may be the module)
    )
    from safecontract.proxy.selection.ranking import select_monitors

    other = []
    demos = walk_demos(seed=3)  # 20,000 frames of 14-D demos
    t = time_calls(lambda: calibrate(demos), repeat=5 if args.quick else 15, warmup=1)
    other.append(["calibrate: 20,000 frames x 14-D (50 episodes)", fmt_us(float(np.median(t))),
                  fmt_us(float(np.percentile(t, 99))), "", str(len(t))])
    rng = np.random.default_rng(4)
    episodes = []
    for i in range(100):
        ok = i % 2 == 0
        steps = rng.normal(0, 1.0 if ok else 1.6, size=(rng.integers(80, 300), 2))
        episodes.append({"success": ok, "actions": (np.cumsum(steps, axis=0) + 256).tolist()})
    body = {"episodes": episodes, "bootstrap": {"resamples": 2000, "seed": 0}}
    t0 = time.perf_counter()
    select_monitors(body)  # warm-up (also parses the body)
    first = time.perf_counter() - t0
    t = time_calls(lambda: select_monitors(body), repeat=3 if args.quick else 7, warmup=0)
    other.append(["select_monitors: 100 episodes (raw actions), 2,000 bootstrap resamples",
                  fmt_us(float(np.median(t))), fmt_us(float(np.percentile(t, 99))), f"first call {fmt_us(first)}",
                  str(len(t))])
    print_table("calibration and monitor selection", ["case", "median", "p99", "note", "n"], other)
    return 0
