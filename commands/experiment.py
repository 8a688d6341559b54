"""`safecontract experiment`: policies x enforcement conditions over the same seeds, with the paper's statistics."""

from __future__ import annotations

import argparse
import logging
import sys

from safecontract.clients.shifts import shift_help
from safecontract.clients.tasks import TASKS
from safecontract.lab.demos import DEFAULT_DEMOS, min_alarm_episodes

TASK_CHOICES = tuple(TASKS)


def register(sub: argparse._SubParsersAction) -> None:
    from safecontract.lab.experiment.config import CONDITIONS, ExperimentConfig

    defaults = ExperimentConfig(task="pusht", policies=[], episodes=1, out="")
    p = sub.add_parser(
        "experiment",
        help="run policies under enforcement conditions over the same seeds; tables and figures",
        description=(
            "Records expert demos, calibrates a contract through the proxy's REST API, starts one policy "
            "server for the policies and one proxy per condition (none = monitor mode: nothing enforced, "
            "violations still recorded), runs every (policy, condition) over seeds S..S+N-1 with the real "
            "openpi-client, and writes DIR/results.json, DIR/table.md (laid out like the paper's Table I, plus the "
            "trust table: steps modified, false alarms on successful episodes, detection on failed ones, lead "
            "time), "
            "DIR/fig_auroc.png, DIR/fig_auroc_heatmap.png (policy x monitor) and DIR/fig_violations.png. "
            "Each DIR/<policy>/<condition> is a run folder "
            "(safecontract select accepts it). The task's expert alone runs first as the nominal row "
            "(--no-nominal leaves it out). Rerunning the same command resumes."
        ),
        epilog=("example: safecontract experiment --task pusht --policy pusht-expert+noise:sigma=25 "
                "--policy pusht-expert+quantize --episodes 50 --conditions none,clip --out runs/exp"),
    )
    p.add_argument("--task", required=True, choices=TASK_CHOICES)
    p.add_argument("--policy", required=True, action="append", metavar="SPEC",
                   help="policy-server spec (scripted, fault profile, LeRobot folder) or ws:// URL of a running "
                   "policy server; repeat for several")
    p.add_argument("--episodes", type=int, required=True, help="episodes per (policy, condition)")
    p.add_argument("--seed", type=int, default=defaults.seed, help=f"episode i uses seed S+i (default {defaults.seed})")
    p.add_argument("--conditions", default=",".join(defaults.conditions),
                   help=f"comma list of {', '.join(CONDITIONS)} (none = the proxy in monitor mode; "
                   f"default {','.join(defaults.conditions)})")
    p.add_argument("--out", required=True, metavar="DIR", help="experiment folder")
    p.add_argument("--workers", type=int, default=defaults.workers,
                   help=f"episodes in parallel local processes (default {defaults.workers})")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run episodes as Ray tasks: 'local' (start an instance here with --workers CPUs), 'auto' or a "
                   "cluster address (workers must reach the loopback proxies: one machine)")
    p.add_argument("--demos", type=int, default=DEFAULT_DEMOS,
                   help=f"expert demos for calibration (default {DEFAULT_DEMOS}). The alarm threshold is a conformal "
                   "quantile over held-out demo episodes: P(nominal episode alarms) <= beta needs at least "
                   f"1/beta - 1 of them ({min_alarm_episodes(defaults.beta)} at beta={defaults.beta:g}); "
                   "at that minimum "
                   "the realised false-alarm rate exceeds 0.10 for ~12%% of calibration sets, with 50 for ~3%% "
                   "(expected 0.039). About 1-1.5 s per PushT demo per core, once")
    p.add_argument("--alpha", type=float, default=defaults.alpha,
                   help="soft tier: the alpha-conformal box, monitored and never enforced "
                   f"(default {defaults.alpha:g})")
    p.add_argument("--beta", type=float, default=defaults.beta,
                   help=f"alarm budget: P(a nominal episode alarms) <= beta, calibrated on demo episodes "
                   f"(default {defaults.beta:g})")
    p.add_argument("--no-nominal", action="store_true",
                   help="do not add the task's expert alone (pusht-expert / aloha-expert) as the first policy")
    p.add_argument("--exec-steps", type=int, default=None, metavar="K",
                   help="actions executed per chunk (default: the policy's action_horizon)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode step cap (task option; default the task's own, 300)")
    p.add_argument("--resamples", type=int, default=defaults.resamples,
                   help=f"bootstrap resamples (default {defaults.resamples})")
    p.add_argument("--layout", choices=("auto", "shared", "per-policy"), default="auto",
                   help="one policy server for all specs (shared), one per spec, or shared when the proxy "
                   "routes by URL path (auto, default)")
    p.add_argument("--per-condition-selection", action="store_true",
                   help="also rank monitors on each enforced condition's episodes")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--shift", action="append", default=None, metavar="KIND=VALUE",
                   help=shift_help("one more world (repeatable): every policy, the expert included, also runs "
                                   "the same seeds in the shifted world, through the 'none' proxy (monitor mode), "
                                   "into DIR/<policy>/shift-KIND=VALUE; results.json ('shifts') and table.md give "
                                   "each policy's and the expert's success there, and whether the shift is "
                                   "benign (does not lower the policy's success). Needs the expert: not with "
                                   "--no-nominal unless it is a --policy."))
    p.add_argument("--detection", action="store_true",
                   help="the failure-detection study: per policy, N (--calibration-episodes) more rollouts in "
                        "distribution on seeds of their own (S+2,000,000+i, into DIR/<policy>/calibration), "
                        "thresholds for every monitor from them (a conformal quantile of their per-episode maxima "
                        "at --beta; on the successes, or all of them when successes are too few, as said), the "
                        "fitted monitor families (observation novelty, dynamics consistency) cross-fitted on them; "
                        "then TPR / FPR, balanced accuracy, median lead and AUROC at steps 50/100/150/200 on the "
                        "'none' runs and every --shift world (results.json policies[NAME].detection, table.md)")
    p.add_argument("--calibration-episodes", type=int, default=None, metavar="M",
                   help="calibration rollouts per policy for --detection (default: --episodes)")
    p.add_argument("--samples", type=int, default=defaults.samples, metavar="N",
                   help="sample dispersion: every proxy asks the policy for N samples per observation (safecontract "
                        "proxy --samples N; 1..16); the rollouts record them, the sample_dispersion_* monitors score "
                        "them, and the table prints the cost (extra inferences per chunk, median added latency) "
                        "(default %(default)s = off)")
    p.add_argument("--no-rerun", action="store_true",
                   help="do not record the proxies' Rerun view (default: DIR/recordings/<condition>-group<n>.rrd)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from safecontract.lab.experiment import ExperimentConfig, ExperimentError, run_experiment
    from safecontract.lab.report import render_table
    from safecontract.lab.stack import StackError, absolute_local_spec

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from safecontract.clients.shifts import parse_shifts

    task_kwargs = {} if args.max_steps is None else {"max_steps": args.max_steps}
    try:
        shifts = [str(s) for s in parse_shifts(args.shift)]  # canonical text: the folder names and the identity
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg = ExperimentConfig(task=args.task, policies=[absolute_local_spec(p) for p in args.policy],
                           episodes=args.episodes, out=args.out,
                           seed=args.seed, conditions=[c.strip() for c in args.conditions.split(",") if c.strip()],
                           demos=args.demos, exec_steps=args.exec_steps, workers=args.workers, ray=args.ray,
                           task_kwargs=task_kwargs, resamples=args.resamples, layout=args.layout,
                           alpha=args.alpha, beta=args.beta, nominal=not args.no_nominal,
                           per_condition_selection=args.per_condition_selection, progress=not args.no_progress,
                           rerun=not args.no_rerun, shifts=shifts, detection=args.detection,
                           calibration_episodes=args.calibration_episodes, samples=args.samples)
    try:
        results = run_experiment(cfg)
    except (ExperimentError, StackError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(render_table(results))
    t = results["timings"]
    print(f"results: {args.out}/results.json, {args.out}/table.md, {args.out}/fig_auroc.png, "
          f"{args.out}/fig_auroc_heatmap.png, "
          f"{args.out}/fig_violations.png ({t['total_s']:.0f} s)")
    return 0
