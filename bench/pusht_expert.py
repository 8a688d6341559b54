"""Benchmark: the scripted PushT expert's success rate, in-process (no network).

    python -m safecontract.bench.pusht_expert --episodes 50 --seed 0 --workers 2

Prints success (coverage > 0.95 within 300 steps), mean/median steps, wall time per episode and
the planner's cost per plan. Wall times depend on the machine and on other load.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np


def _episode(args: tuple[int, int, int | None, bool]) -> dict[str, Any]:
    seed, horizon, exec_steps, cheap = args
    from safecontract.clients.pusht import PushTTask
    from safecontract.lab.demos import rollout_local
    from safecontract.sim_server.policies.pusht_expert import ExpertConfig, PushTExpert

    global _TASK
    if _TASK is None:
        _TASK = PushTTask()
    policy = PushTExpert(horizon, ExpertConfig.cheap() if cheap else None)
    ep = rollout_local(_TASK, policy, seed, exec_steps=exec_steps)
    rec = ep.record()
    rec["plans"] = policy.stats.plans
    rec["replans_on_drift"] = policy.stats.replans_on_drift
    rec["plan_ms"] = policy.stats.plan_ms
    return rec


_TASK = None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.bench.pusht_expert", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="first seed; episode i uses seed+i")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--horizon", type=int, default=8, help="expert chunk length H (default 8)")
    p.add_argument("--exec-steps", type=int, default=None, help="executed steps per chunk K (default H)")
    p.add_argument("--cheap", action="store_true", help="the cheaper planner setting")
    p.add_argument("--json", default=None, help="also write the per-episode records here")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.workers < 1:
        p.error("--episodes and --workers must be >= 1")
    jobs = [(a.seed + i, a.horizon, a.exec_steps, a.cheap) for i in range(a.episodes)]
    t0 = time.perf_counter()
    if a.workers == 1:
        recs = [_episode(j) for j in jobs]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=a.workers, mp_context=mp.get_context("spawn")) as pool:
            recs = list(pool.map(_episode, jobs))
    wall = time.perf_counter() - t0
    succ = [r for r in recs if r["success"]]
    steps = np.array([r["steps"] for r in recs], dtype=float)
    s_steps = np.array([r["steps"] for r in succ], dtype=float)
    plan_ms = np.array([m for r in recs for m in r["plan_ms"]], dtype=float)
    ep_wall = np.array([r["wall_s"] for r in recs], dtype=float)
    total_steps = float(steps.sum())
    rows = [
        ("episodes", f"{len(recs)} (seeds {a.seed}..{a.seed + a.episodes - 1})"),
        ("success", f"{len(succ)}/{len(recs)} = {100.0 * len(succ) / len(recs):.1f} %"),
        ("steps, all: mean / median", f"{steps.mean():.1f} / {np.median(steps):.0f}"),
        ("steps, successes: mean / median / max",
         f"{s_steps.mean():.1f} / {np.median(s_steps):.0f} / {s_steps.max():.0f}" if len(succ) else "-"),
        ("wall per episode: mean / median (s)", f"{ep_wall.mean():.2f} / {np.median(ep_wall):.2f}"),
        ("plans per episode (mean)", f"{np.mean([r['plans'] for r in recs]):.1f}"),
        ("re-plans on drift (total)", f"{sum(r['replans_on_drift'] for r in recs)}"),
        ("per plan: median / p90 / max (ms)",
         f"{np.median(plan_ms):.0f} / {np.percentile(plan_ms, 90):.0f} / {plan_ms.max():.0f}"),
        ("planning per control step (ms)", f"{plan_ms.sum() / max(total_steps, 1.0):.1f}"),
        ("failed seeds", ", ".join(str(r["seed"]) for r in recs if not r["success"]) or "none"),
        ("total wall (s)", f"{wall:.1f} on {a.workers} worker(s)"),
        ("config", f"H={a.horizon} K={a.exec_steps or a.horizon} {'cheap' if a.cheap else 'default'} planner"),
    ]
    width = max(len(k) for k, _ in rows)
    print("PushT scripted expert (in-process)")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "records": recs, "wall_s": wall}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
