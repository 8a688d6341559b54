"""Evaluate a LeRobot checkpoint folder on seeded episodes through the project's own path.

``LeRobotPolicy`` (what ``safecontract policy-server`` serves) in-process + the task client
(``clients.tasks.make_task``, e.g. PushT) + ``lab.demos.rollout_local``: the same observation
contract as the network runner, no server. PushT: success = coverage > 0.95, 300 steps max;
``mean_max_coverage`` is the mean over episodes of each episode's best coverage.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def evaluate_checkpoint(folder: str | Path, seeds: Sequence[int], *, task_name: str = "pusht",
                        exec_steps: int | None = None, max_steps: int | None = None) -> dict[str, Any]:
    """Run one episode per seed; returns success_rate, mean_max_coverage, episodes, wall_s.

    exec_steps: actions executed per chunk (default: the served chunk, the config's n_action_steps).
    """
    from safecontract.clients.tasks import make_task
    from safecontract.lab.demos import rollout_local
    from safecontract.sim_server.policies.lerobot_policy import LeRobotPolicy

    t0 = time.perf_counter()
    policy = LeRobotPolicy(folder)
    task_kw: dict[str, Any] = {"obs_keys": policy.metadata["obs_keys"]}
    if max_steps is not None:
        task_kw["max_steps"] = int(max_steps)
    task = make_task(task_name, **task_kw)
    episodes = []
    infer_ms: list[float] = []
    try:
        for seed in seeds:
            ep = rollout_local(task, policy, int(seed), exec_steps=exec_steps)
            episodes.append(ep.record())
            infer_ms.extend(ep.infer_ms)
    finally:
        task.close()
    n = max(1, len(episodes))
    covs = [e["max_coverage"] for e in episodes if e["max_coverage"] is not None]
    return {
        "episodes": len(episodes),
        "successes": sum(bool(e["success"]) for e in episodes),
        "success_rate": sum(bool(e["success"]) for e in episodes) / n,
        "mean_max_coverage": (sum(covs) / len(covs)) if covs else None,
        "median_infer_ms": sorted(infer_ms)[len(infer_ms) // 2] if infer_ms else None,
        "wall_s": round(time.perf_counter() - t0, 2),
        "per_episode": episodes,
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m safecontract.lab.train.evaluate CHECKPOINT [--episodes 20] [--seed 0]``: print JSON."""
    import argparse
    import json
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    p = argparse.ArgumentParser(prog="python -m safecontract.lab.train.evaluate",
                                description="Evaluate a LeRobot checkpoint folder on seeded episodes (in-process).")
    p.add_argument("checkpoint", help="save_pretrained folder, e.g. RUN/final or RUN/checkpoints/004000")
    p.add_argument("--episodes", type=int, default=20, help="episodes (default 20)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0: seeds 0..E-1)")
    p.add_argument("--task", default="pusht", help="task (default pusht)")
    p.add_argument("--exec-steps", type=int, default=None, help="actions executed per chunk (default: served chunk)")
    p.add_argument("--per-episode", action="store_true", help="include every episode's record")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    res = evaluate_checkpoint(args.checkpoint, range(args.seed, args.seed + args.episodes), task_name=args.task,
                              exec_steps=args.exec_steps)
    if not args.per_episode:
        res.pop("per_episode")
    print(json.dumps({"checkpoint": str(Path(args.checkpoint).resolve()), **res}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
