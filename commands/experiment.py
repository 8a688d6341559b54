"""`safecontract experiment`: policies x enforcement conditions over the same seeds, with the paper's statistics."""

from __future__ import annotations

import argparse
import logging
import sys

from safecontract.clients.tasks import TASKS

TASK_CHOICES = tuple(TASKS)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "experiment",
        help="run policies under enforcement conditions over the same seeds; tables and figures",
        description=(
            "Records expert demos, calibrates a contract through the proxy's REST API, starts one policy "
            "server for the policies and one proxy per condition (none = monitor mode: nothing enforced, "
            "violations still recorded), runs every (policy, condition) over seeds S..S+N-1 with the real "
            "openpi-client, and writes DIR/results.json, DIR/table.md (laid out like the paper's Table I), "
            "DIR/fig_auroc.png and DIR/fig_violations.png. Each DIR/<policy>/<condition> is a run folder "
            "(safecontract select accepts it). Rerunning the same command resumes."
        ),
        epilog=("example: safecontract experiment --task pusht --policy pusht-expert+noise:sigma=25 "
                "--policy pusht-expert+quantize --episodes 50 --conditions none,clip --out runs/exp"),
    )
    p.add_argument("--task", required=True, choices=TASK_CHOICES)
    p.add_argument("--policy", required=True, action="append", metavar="SPEC",
                   help="policy-server spec (scripted, fault profile, LeRobot folder) or ws:// URL of a running "
                   "policy server; repeat for several")
    p.add_argument("--episodes", type=int, required=True, help="episodes per (policy, condition)")
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed S+i (default 0)")
    p.add_argument("--conditions", default="none,clip", help="comma list of none, clip, scale, reject (default none,clip)")
    p.add_argument("--out", required=True, metavar="DIR", help="experiment folder")
    p.add_argument("--workers", type=int, default=1, help="episodes in parallel local processes (default 1)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run episodes as Ray tasks: 'local' (start an instance here with --workers CPUs), 'auto' or a "
                   "cluster address (workers must reach the loopback proxies: one machine)")
    p.add_argument("--demos", type=int, default=20, help="expert demos for calibration (default 20)")
    p.add_argument("--exec-steps", type=int, default=None, metavar="K",
                   help="actions executed per chunk (default: the policy's action_horizon)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode step cap (task option; default the task's own, 300)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--layout", choices=("auto", "shared", "per-policy"), default="auto",
                   help="one policy server for all specs (shared), one per spec, or shared when the proxy "
                   "routes by URL path (auto, default)")
    p.add_argument("--per-condition-selection", action="store_true",
                   help="also rank monitors on each enforced condition's episodes")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-rerun", action="store_true",
                   help="do not record the proxies' Rerun view (default: DIR/recordings/<condition>-group<n>.rrd)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from safecontract.lab.experiment import ExperimentConfig, ExperimentError, run_experiment
    from safecontract.lab.report import render_table
    from safecontract.lab.stack import StackError

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    task_kwargs = {} if args.max_steps is None else {"max_steps": args.max_steps}
    cfg = ExperimentConfig(task=args.task, policies=list(args.policy), episodes=args.episodes, out=args.out,
                           seed=args.seed, conditions=[c.strip() for c in args.conditions.split(",") if c.strip()],
                           demos=args.demos, exec_steps=args.exec_steps, workers=args.workers, ray=args.ray,
                           task_kwargs=task_kwargs, resamples=args.resamples, layout=args.layout,
                           per_condition_selection=args.per_condition_selection, progress=not args.no_progress,
                           rerun=not args.no_rerun)
    try:
        results = run_experiment(cfg)
    except (ExperimentError, StackError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(render_table(results))
    t = results["timings"]
    print(f"results: {args.out}/results.json, {args.out}/table.md, {args.out}/fig_auroc.png, "
          f"{args.out}/fig_violations.png ({t['total_s']:.0f} s)")
    return 0
