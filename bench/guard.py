"""Guard-core benchmark: SafetyGuard.step, calibration and monitor selection (medians).

    python -m safecontract.bench guard [--quick]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from safecontract.bench._timing import fmt_us, print_table, time_calls


def smooth_episodes(n_episodes: int, length: int, dim: int, seed: int) -> list[np.ndarray]:
    """Smooth random-walk demonstrations: (length, dim) each, unit-ish scale."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n_episodes):
        vel = np.cumsum(rng.normal(0, 0.002, size=(length, dim)), axis=0)
        eps.append(np.cumsum(vel, axis=0) + rng.normal(0, 0.3, size=dim))
    return eps


def bench_step(horizon: int, dim: int, repeat: int, part: str = "step") -> tuple[np.ndarray, dict]:
    from safecontract.proxy import SafetyGuard

    demos = smooth_episodes(40, 400, dim, seed=1)
    guard = SafetyGuard.from_demos(demos, mode="clip")
    rng = np.random.default_rng(2)
    # Chunks that continue a demo-like trajectory, with a few violations mixed in.
    chunks = []
    start = demos[0][0]
    for i in range(64):
        c = start + np.cumsum(rng.normal(0, 0.003, size=(horizon, dim)), axis=0)
        if i % 8 == 0:
            c[horizon // 2] += 5.0  # an out-of-bounds spike
        chunks.append(c)
        start = c[-1]
    it = iter(range(10**9))

    def call() -> None:
        chunk = chunks[next(it) % len(chunks)]
        if part == "step":
            guard.step(chunk)
        else:  # what the proxy does before it answers: enforcement only (observe runs after the send)
            guard.enforce_chunk(chunk)
            guard._pending = None

    times = time_calls(call, repeat=repeat, warmup=50)
    _, report = guard.step(chunks[0])
    return times, {"monitors": len(report.monitors), "p_values": len(report.p_values)}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m safecontract.bench guard", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args(argv)
    rep = 300 if args.quick else 2000

    from safecontract.proxy import calibrate, select_monitors

    rows = []
    for horizon, dim in ((50, 14), (10, 2)):
        t, info = bench_step(horizon, dim, rep)
        med = float(np.median(t))
        rows.append([f"SafetyGuard.step ({horizon}, {dim}), clip, {info['monitors']} monitors + p-values + CUSUM",
                     fmt_us(med), fmt_us(float(np.percentile(t, 99))), f"{med / horizon * 1e6:.2f} µs", str(rep)])
    for horizon, dim in ((50, 14), (10, 2)):
        t, _ = bench_step(horizon, dim, rep, part="enforce")
        med = float(np.median(t))
        rows.append([f"SafetyGuard.enforce_chunk ({horizon}, {dim}), clip (the proxy's pre-send part)",
                     fmt_us(med), fmt_us(float(np.percentile(t, 99))), f"{med / horizon * 1e6:.2f} µs", str(rep)])

    demos = smooth_episodes(50, 400, 14, seed=3)  # 20,000 frames of 14-D demos
    t = time_calls(lambda: calibrate(demos), repeat=5 if args.quick else 15, warmup=1)
    rows.append(["calibrate: 20,000 frames x 14-D (50 episodes)", fmt_us(float(np.median(t))),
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
    rows.append(["select_monitors: 100 episodes (raw actions), 2,000 bootstrap resamples",
                 fmt_us(float(np.median(t))), fmt_us(float(np.percentile(t, 99))), f"first call {fmt_us(first)}",
                 str(len(t))])

    print_table(
        f"guard core benchmark ({platform.processor() or platform.machine()}, numpy {np.__version__})",
        ["case", "median", "p99", "per step / note", "n"],
        rows,
    )
    return 0
