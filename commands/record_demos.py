"""`safecontract record-demos --task pusht --episodes N --out FILE.npz|DIR`: expert demos, in-process.

``--format lerobot --out DIR`` writes a LeRobotDataset (lab/lerobot_dataset.py) instead of a demo file.
"""

from __future__ import annotations

import argparse
import sys

from safecontract.clients.tasks import TASKS


def register(sub: argparse._SubParsersAction) -> None:
    from safecontract.lab.demos import DEFAULT_DEMOS

    p = sub.add_parser(
        "record-demos",
        help="record scripted-expert demonstrations in-process (no server)",
        description=(
            "Run the task's scripted expert in-process (no network) for N seeded episodes (seeds "
            "S..S+N-1) and write the executed actions in the format 'safecontract calibrate' reads: "
            ".npz with one (T_i, D) array per episode (episode_0000, ...), or .json "
            '{"episodes": [{"actions": ..., "seed": ..., "steps": ...}]}. Only successful episodes '
            "are kept unless --keep-failed. With --format lerobot, --out is a folder that becomes a local "
            "LeRobotDataset (parquet + meta, LeRobot 0.6.1, never the Hub): action, observation.state, "
            "observation.environment_state where the task has one (PushT: the T's 16 keypoint coordinates) "
            "and, with --cameras, rendered frames; what LeRobot policies train on and calibrate reads."
        ),
        epilog=("examples: safecontract record-demos --task pusht --episodes 50 --seed 1000 --out demos/pusht.npz; "
                "safecontract record-demos --task pusht --episodes 200 --format lerobot --out data/pusht"),
    )
    p.add_argument("--task", default="pusht", choices=tuple(TASKS),
                   help="task (default pusht)")
    p.add_argument("--episodes", type=int, default=DEFAULT_DEMOS,
                   help=f"episodes to run (default {DEFAULT_DEMOS}: enough held-out episodes for the alarm's beta)")
    p.add_argument("--seed", type=int, default=1000,
                   help="first seed (default 1000: apart from the evaluation seeds 0..)")
    p.add_argument("--out", required=True,
                   help="output file (.npz or .json), or the dataset folder with --format lerobot")
    p.add_argument("--format", dest="out_format", default="auto", choices=("auto", "npz", "json", "lerobot"),
                   help="output format (default auto: by the --out suffix; lerobot: a LeRobotDataset folder)")
    p.add_argument("--cameras", action="store_true",
                   help="with --format lerobot: also record the task's camera frame at every step (slow)")
    p.add_argument("--repo-id", default=None,
                   help="with --format lerobot: the dataset's repo id label (default local/<folder name>)")
    p.add_argument("--keep-failed", action="store_true", help="keep failed episodes too")
    p.add_argument("--exec-steps", type=int, default=None, metavar="K",
                   help="actions executed per chunk (default: the expert's action horizon)")
    p.add_argument("--horizon", type=int, default=None, metavar="H", help="expert chunk length (default 8)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from safecontract.lab.demos import record_demos

    policy_kw = {"action_horizon": args.horizon} if args.horizon is not None else {}
    try:
        summary = record_demos(args.task, args.episodes, args.seed, args.out, keep_failed=args.keep_failed,
                               exec_steps=args.exec_steps, workers=args.workers, policy_kw=policy_kw,
                               progress=not args.no_progress, out_format=args.out_format, cameras=args.cameras,
                               repo_id=args.repo_id)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(summary.format())
    steps = [r["steps"] for r in summary.records if r["success"]]
    if steps:
        print(f"steps of successful episodes: mean {sum(steps) / len(steps):.1f}, min {min(steps)}, max {max(steps)}")
    return 0 if summary.kept > 0 else 1
