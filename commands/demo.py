"""`safecontract demo`: the main job on embedded defaults (see lab/demo.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from safecontract.clients.tasks import TASKS
from safecontract.proxy.modes import MODES

_DESCRIPTION = """\
The main job, end to end, with nothing to configure: records PushT demonstrations with the scripted
expert (cached after the first run), starts a policy server and the safety proxy as local processes on
free loopback ports, calibrates a contract through the proxy's REST API, runs seeded PushT episodes of
several synthetic fault profiles through the proxy with the real openpi client, ranks the health
monitors by how well they predict failure (POST /v1/monitors/select), prints a summary, and writes a
run folder (episodes, contract, calibration report, Rerun recording). Every process is stopped at
the end, also on Ctrl-C.

The fault profiles are synthetic transformations of the expert's action chunks that imitate failure
signatures (jitter, discrete jumps, stalls); they are not models of real policy architectures.
"""

_EPILOG = """\
examples:
  safecontract demo
  safecontract demo --episodes 30 --rerun web            # watch it live in a browser
  safecontract demo --task aloha-transfer-cube           # 14-DOF bimanual ALOHA, MJCF joint limits
  safecontract demo --profile pusht-expert+stall --profile pusht-expert+quantize:step=48
  safecontract demo --policy-server ws://127.0.0.1:8000  # your own PushT policy server
  safecontract demo --profile ./checkpoints/act_pusht    # your own LeRobot checkpoint
"""


def register(sub: argparse._SubParsersAction) -> None:
    from safecontract.lab.demo import DEFAULT_PROFILES
    from safecontract.lab.demos import DEFAULT_DEMOS

    p = sub.add_parser("demo", help="the main job: demos, calibration, proxy, episodes, monitor ranking",
                       description=_DESCRIPTION, epilog=_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pusht", choices=tuple(TASKS),
                   help="simulated task (default pusht). ALOHA calibrates a 14-D contract inside the MJCF "
                   "joint limits from scripted-expert demonstrations")
    p.add_argument("--episodes", type=int, default=12, help="episodes per profile (default 12)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed+i; default 0)")
    p.add_argument("--profile", action="append", dest="profiles", metavar="SPEC",
                   help="policy spec to run (repeatable): a fault profile of the expert, any policy "
                   f"server spec, or a LeRobot checkpoint folder (default: {', '.join(DEFAULT_PROFILES)})")
    p.add_argument("--policy-server", metavar="URL", default=None,
                   help="use your running PushT policy server (ws://HOST:PORT) instead of starting one")
    p.add_argument("--mode", default="clip", choices=MODES,
                   help="the proxy's enforcement mode (default clip)")
    p.add_argument("--demos", type=int, default=DEFAULT_DEMOS, dest="demo_episodes",
                   help=f"expert demonstrations to calibrate from (default {DEFAULT_DEMOS}; cached). The alarm "
                   "threshold rests on held-out demo episodes: beta needs at least 1/beta - 1 of them, and 50 "
                   "keep the realised false-alarm rate near beta (see safecontract experiment --help)")
    p.add_argument("--alpha", type=float, default=0.05,
                   help="soft tier: the alpha-conformal box, monitored and never enforced (default 0.05)")
    p.add_argument("--beta", type=float, default=0.05,
                   help="alarm budget: P(a nominal episode alarms) <= beta (default 0.05)")
    p.add_argument("--workers", type=int, default=2, help="episodes run in parallel (default 2)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/demo-TIMESTAMP)")
    p.add_argument("--rerun", action="append", default=None, metavar="OUTPUT",
                   help="extra Rerun outputs of the proxy, repeatable: web (live viewer in the browser), "
                   "spawn, connect=URL, save=FILE; the demo always records DIR/rerun.rrd unless 'off'")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="where demonstrations are cached "
                   "(default $XDG_CACHE_HOME/safecontract or ~/.cache/safecontract)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _rerun_outputs(given: list[str] | None) -> list[str]:
    """The demo always records DIR/rerun.rrd unless told `off` or given its own save=FILE."""
    given = list(given or [])
    if "off" in given:
        return [g for g in given if g != "off"] or ["off"]
    if not any(g.partition("=")[0] == "save" for g in given):
        given.insert(0, "save")
    return given


def run(args: argparse.Namespace) -> int:
    import sys

    from safecontract.lab.demo import TASK_PROFILES, DemoOptions, run_demo

    if args.episodes < 1 or args.workers < 1 or args.demo_episodes < 2:
        print("error: --episodes and --workers must be >= 1 and --demos >= 2", file=sys.stderr)
        return 2
    if not (0 < args.alpha < 1 and 0 < args.beta < 1):
        print("error: --alpha and --beta must be in (0, 1)", file=sys.stderr)
        return 2
    profiles = args.profiles or list(TASK_PROFILES[args.task])
    if args.policy_server:
        profiles = [args.policy_server]
    opts = DemoOptions(out=args.out, task=args.task, episodes=args.episodes, seed=args.seed, profiles=profiles,
                       demo_episodes=args.demo_episodes, workers=args.workers, mode=args.mode,
                       alpha=args.alpha, beta=args.beta,
                       policy_server=args.policy_server, rerun=_rerun_outputs(args.rerun),
                       cache_dir=args.cache_dir, quiet=args.quiet)
    try:
        return run_demo(opts)
    except KeyboardInterrupt:
        print("\ndemo interrupted: every process was stopped", file=sys.stderr)
        return 130
