"""Benchmark: how hard each shifted world is for the scripted PushT expert, in-process (no network, no proxy).

    python -m safecontract.bench.pusht_shifts --episodes 10 --seed 0 --workers 2 \\
        --shift block_scale=1.2 --shift block_scale=1.4 --shift damping=0.5 ...

Runs ``pusht-expert`` (the policy server's own, H = K = 8) on seeds S..S+N-1 in distribution and in every
``--shift`` world (``clients/shifts.py``), the same seeds in each, and prints a Markdown table: success
k/n with a Wilson 95% CI, mean steps, mean final max coverage, and wall time per episode. Wall times depend
on the machine and its load; a shift the expert's cloned simulator does not model makes it re-plan more.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

#: Two strengths of every kind (a milder, a stronger one).
DEFAULT_SHIFTS = ("block_scale=1.2", "block_scale=1.4", "damping=0.1", "damping=0.5", "cog=0,60", "cog=0,90",
                  "push=300", "push=1000", "obs_noise=2", "obs_noise=8", "obs_delay=1", "obs_delay=3")

_TASKS: dict[str, Any] = {}


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval of k successes in n trials (a benchmark keeps to the public API)."""
    p, d = k / n, 1.0 + z * z / n
    c, h = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def _episode(job: tuple[str | None, int]) -> dict[str, Any]:
    shift, seed = job
    from safecontract.clients.tasks import make_task
    from safecontract.lab.demos import rollout_local
    from safecontract.sim_server.policies import make_policy

    policy = make_policy("pusht-expert")
    key = shift or ""
    if key not in _TASKS:
        _TASKS[key] = make_task("pusht", obs_keys=policy.metadata.get("obs_keys"), shift=shift)
    ep = rollout_local(_TASKS[key], policy, seed)
    return {"shift": shift, **ep.record()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.bench.pusht_shifts", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=10, help="seeds per world (default 10)")
    p.add_argument("--seed", type=int, default=0, help="first seed; episode i uses seed+i")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--shift", action="append", default=None, metavar="KIND=VALUE",
                   help=f"a world to measure, repeatable (default: {' '.join(DEFAULT_SHIFTS)})")
    p.add_argument("--json", default=None, help="also write the per-episode records here")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.workers < 1:
        p.error("--episodes and --workers must be >= 1")
    from safecontract.clients.shifts import parse_shifts

    try:
        worlds: list[str | None] = [None, *(str(s) for s in parse_shifts(a.shift or DEFAULT_SHIFTS))]
    except ValueError as exc:
        p.error(str(exc))
    jobs = [(w, a.seed + i) for w in worlds for i in range(a.episodes)]
    t0 = time.perf_counter()
    if a.workers == 1:
        recs = [_episode(j) for j in jobs]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=a.workers, mp_context=mp.get_context("spawn")) as pool:
            recs = list(pool.map(_episode, jobs, chunksize=a.episodes))  # one world per chunk: one env each
    wall = time.perf_counter() - t0
    print(f"PushT scripted expert (pusht-expert, in-process) per world, seeds {a.seed}..{a.seed + a.episodes - 1}")
    print("")
    print("| world | expert success | 95% CI | mean steps | mean max coverage | wall per episode (s) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for w in worlds:
        rs = [r for r in recs if r["shift"] == w]
        k = sum(1 for r in rs if r["success"])
        lo, hi = _wilson(k, len(rs))
        steps = sum(r["steps"] for r in rs) / len(rs)
        cov = sum(float(r["max_coverage"] or 0.0) for r in rs) / len(rs)
        per = sum(r["wall_s"] for r in rs) / len(rs)
        print(f"| {'in distribution' if w is None else f'`{w}`'} | {k}/{len(rs)} | [{lo:.2f}, {hi:.2f}] | "
              f"{steps:.0f} | {cov:.2f} | {per:.2f} |")
    print("")
    print(f"total wall {wall:.0f} s on {a.workers} worker(s)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "records": recs, "wall_s": wall}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
