"""Benchmark: the scripted ALOHA expert's success rate, in-process (no network, rendering off).

    python -m safecontract.bench.aloha_expert --task transfer-cube --episodes 50 --seed 0 --workers 2
    python -m safecontract.bench.aloha_expert --task insertion --episodes 50 --seed 0 --workers 2

Episode i uses seed+i; each runs on the real gym-aloha env (``AlohaTask``) until ``is_success`` or
300 steps, executing K steps of every (H, 14) chunk (default K = H). Prints the success rate (with
a Wilson 95 % interval), the step of first success, wall time per episode, policy time per call,
and how many executed actions left the MJCF robot profile (should be 0). Wall times depend on the
machine and on other load.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

import numpy as np

_STATE: dict[str, Any] = {}  # per worker process: the env and the expert, reused across episodes


def _worker_pair(task: str, horizon: int) -> tuple[Any, Any, np.ndarray, np.ndarray]:
    key = (task, horizon)
    if _STATE.get("key") != key:
        from safecontract.clients.aloha import AlohaTask
        from safecontract.sim_server.policies.aloha_expert import AlohaExpert

        if "task" in _STATE:
            _STATE["task"].close()
        env = AlohaTask(task, render=False)
        prof = env.robot_profile()
        _STATE.update(key=key, task=env, policy=AlohaExpert(task, action_horizon=horizon),
                      lower=np.asarray(prof["lower"]), upper=np.asarray(prof["upper"]))
    return _STATE["task"], _STATE["policy"], _STATE["lower"], _STATE["upper"]


def run_episode(args: tuple[str, int, int, int | None]) -> dict[str, Any]:
    """One seeded episode -> JSON-safe record (seed, success, steps, wall_s, infer_ms, out_of_profile)."""
    task, seed, horizon, exec_steps = args
    from safecontract.lab.demos import rollout_local

    env, policy, lower, upper = _worker_pair(task, horizon)
    ep = rollout_local(env, policy, seed, exec_steps=exec_steps)
    acts = ep.actions
    outside = int(np.sum(np.any((acts < lower) | (acts > upper), axis=1))) if len(acts) else 0
    return {
        "seed": int(seed),
        "success": bool(ep.success),
        "steps": int(ep.steps),
        "wall_s": round(ep.wall_s, 4),
        "infer_ms_median": float(np.median(ep.infer_ms)) if ep.infer_ms else 0.0,
        "infer_ms_max": float(np.max(ep.infer_ms)) if ep.infer_ms else 0.0,
        "out_of_profile_steps": outside,
    }


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for k successes out of n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.bench.aloha_expert", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="transfer-cube", choices=("transfer-cube", "insertion"))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="first seed; episode i uses seed+i")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--horizon", type=int, default=10, help="expert chunk length H (default 10)")
    p.add_argument("--exec-steps", type=int, default=None, help="executed steps per chunk K (default H)")
    p.add_argument("--json", default=None, help="also write the per-episode records here")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.workers < 1 or a.horizon < 1:
        p.error("--episodes, --workers and --horizon must be >= 1")
    if a.exec_steps is not None and not 1 <= a.exec_steps <= a.horizon:
        p.error("--exec-steps must be in [1, horizon]")
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # inherited by spawned workers
    jobs = [(a.task, a.seed + i, a.horizon, a.exec_steps) for i in range(a.episodes)]
    t0 = time.perf_counter()
    if a.workers == 1:
        recs = [run_episode(j) for j in jobs]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=a.workers, mp_context=mp.get_context("spawn")) as pool:
            recs = list(pool.map(run_episode, jobs))
    wall = time.perf_counter() - t0
    n = len(recs)
    succ = [r for r in recs if r["success"]]
    k = len(succ)
    lo, hi = wilson(k, n)
    s_steps = np.array([r["steps"] for r in succ], dtype=float)
    ep_wall = np.array([r["wall_s"] for r in recs], dtype=float)
    infer_med = np.array([r["infer_ms_median"] for r in recs], dtype=float)
    infer_max = max(r["infer_ms_max"] for r in recs)
    rows = [
        ("task", f"aloha-{a.task}"),
        ("episodes", f"{n} (seeds {a.seed}..{a.seed + a.episodes - 1})"),
        ("success", f"{k}/{n} = {100.0 * k / n:.1f} % (Wilson 95 %: {100 * lo:.1f}-{100 * hi:.1f} %)"),
        ("first-success step: min / median / mean / max",
         f"{s_steps.min():.0f} / {np.median(s_steps):.0f} / {s_steps.mean():.1f} / {s_steps.max():.0f}" if k else "-"),
        ("wall per episode: mean / median / max (s)",
         f"{ep_wall.mean():.2f} / {np.median(ep_wall):.2f} / {ep_wall.max():.2f}"),
        ("infer per call: median / max (ms)", f"{np.median(infer_med):.1f} / {infer_max:.1f}"),
        ("steps outside the robot profile", f"{sum(r['out_of_profile_steps'] for r in recs)}"),
        ("failed seeds", ", ".join(str(r["seed"]) for r in recs if not r["success"]) or "none"),
        ("total wall (s)", f"{wall:.1f} on {a.workers} worker(s)"),
        ("config", f"H={a.horizon} K={a.exec_steps or a.horizon}, rendering off"),
    ]
    width = max(len(key) for key, _ in rows)
    print("ALOHA scripted expert (in-process)")
    for key, v in rows:
        print(f"  {key:<{width}}  {v}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "records": recs, "wall_s": wall}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
