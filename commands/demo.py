"""`safecontract demo`: the main job on embedded defaults (see lab/demo.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from safecontract.clients.shifts import shift_help
from safecontract.clients.tasks import TASKS
from safecontract.proxy.enforcement.modes import mode_names

_DESCRIPTION = """\
The main job, end to end, with nothing to configure. Every process (a policy server, the safety proxy)
runs locally on free loopback ports and is stopped at the end, also on Ctrl-C; a run folder keeps
everything (episodes, contract, calibration report, summary.json, rerun.rrd, service logs).

PushT, by default: does the proxy warn before a learned policy fails? The shipped LeRobot Diffusion
(data/checkpoints/pusht/diffusion_s4-010000, or --checkpoint) runs through the proxy. Scripted-expert
demonstrations calibrate the contract (POST /v1/contracts/NAME/calibrate); the expert alone runs first
(the trust reference: steps modified, alarms on its successes); the policy's own calibration rollouts
(--calibration-episodes, in its own world, seeds 2,000,000+; recorded once and cached, ~2 s each)
calibrate the policy alarm (POST /v1/contracts/NAME/calibrate-policy: the dynamics residual's threshold
from the successes' per-episode maxima at --policy-beta); then test episodes in distribution and in each
--shift world (default block_scale=1.4: the T 1.4x its size), on the same seeds. It prints the
detection table (TPR on the shifted world's failures, FPR on in-distribution successes, balanced
accuracy, median lead, the length-only baseline) and what the proxy's live alarm did in the same
episodes. About 2.5 minutes once cached; the first run adds ~4 minutes of calibration rollouts.

--synthetic (and every non-PushT task, or --profile / --policy-server): the failure sources are ranked
instead. Sources: learned LeRobot checkpoints when at least two are found under
$SAFECONTRACT_CHECKPOINTS/TASK (default: checkpoints/TASK in the repository), otherwise synthetic fault
profiles of the scripted expert (seeded transformations of its action chunks that imitate failure
signatures: jitter, stalls; not models of real policy architectures, and the demo says so). Seeded
episodes of each source run through the proxy with the real openpi client (the robot sends its camera
frames, so the Rerun recording shows what it saw); the monitors are ranked per source by how well they
predict failure (POST /v1/monitors/select), and the finding (each source's best monitor, with its
AUROC and CI, and what it means), the length-confound check and the trust numbers are printed.
"""

_EPILOG = """\
examples:
  safecontract demo                                      # the shipped Diffusion, in its world and block_scale=1.4
  safecontract demo --shift damping=0.5 --shift block_scale=1.4
  safecontract demo --checkpoint data/checkpoints/pusht/vqbet_state-014000
  safecontract demo --synthetic                          # synthetic fault profiles, monitors ranked per source
  safecontract demo --episodes 30 --rerun web            # watch it live in a browser
  safecontract demo --task aloha-transfer-cube           # 14-DOF bimanual ALOHA, MJCF joint limits
  safecontract demo --profile pusht-expert+stall --profile pusht-expert+quantize:step=48
  safecontract demo --policy-server ws://127.0.0.1:8000  # your own PushT policy server
  safecontract demo --profile ./checkpoints/act_pusht    # your own LeRobot checkpoint
"""


def register(sub: argparse._SubParsersAction) -> None:
    from safecontract.lab.demo import DEFAULT_EPISODES, DEFAULT_NOMINAL_EPISODES, DEFAULT_PROFILES
    from safecontract.lab.demo_learned import (
        DEFAULT_CALIBRATION_EPISODES,
        DEFAULT_POLICY_BETA,
        DEFAULT_SHIFT,
        DEFAULT_TEST_EPISODES,
    )
    from safecontract.lab.demos import DEFAULT_DEMOS

    p = sub.add_parser("demo", help="the main job: demos, calibration, proxy, episodes, monitor ranking",
                       description=_DESCRIPTION, epilog=_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pusht", choices=tuple(TASKS),
                   help="simulated task (default pusht). ALOHA calibrates a 14-D contract inside the MJCF "
                   "joint limits from scripted-expert demonstrations")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"test episodes per world of the learned policy (default {DEFAULT_TEST_EPISODES}); with "
                   f"--synthetic, episodes per source (default {DEFAULT_EPISODES})")
    p.add_argument("--synthetic", action="store_true",
                   help="rank the monitors on failure sources (synthetic fault profiles of the expert, or the learned "
                   "checkpoints found) instead of the learned-policy detection demo")
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="the LeRobot checkpoint the learned-policy demo runs (default: the shipped "
                   "data/checkpoints/pusht/diffusion_s4-010000)")
    p.add_argument("--calibration-episodes", type=int, default=DEFAULT_CALIBRATION_EPISODES,
                   help="the learned policy's calibration rollouts in its own world, recorded once and cached "
                   f"(default {DEFAULT_CALIBRATION_EPISODES})")
    p.add_argument("--policy-beta", type=float, default=DEFAULT_POLICY_BETA,
                   help="the policy alarm's budget: P(a new successful in-distribution episode alarms) <= it "
                   f"(default {DEFAULT_POLICY_BETA})")
    p.add_argument("--nominal-episodes", type=int, default=DEFAULT_NOMINAL_EPISODES,
                   help="episodes of the task's expert alone, the trust numbers' reference row "
                   f"(default {DEFAULT_NOMINAL_EPISODES}; 0: none)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed+i; default 0)")
    p.add_argument("--profile", action="append", dest="profiles", metavar="SPEC",
                   help="failure source to run (repeatable): a fault profile of the expert, any policy "
                   "server spec, or a LeRobot checkpoint folder (default: the learned checkpoints found, else "
                   f"{', '.join(DEFAULT_PROFILES)})")
    p.add_argument("--policy-server", metavar="URL", default=None,
                   help="use your running PushT policy server (ws://HOST:PORT) instead of starting one")
    p.add_argument("--mode", default="clip", choices=mode_names(),
                   help="the proxy's enforcement mode (default clip)")
    p.add_argument("--demos", type=int, default=DEFAULT_DEMOS, dest="demo_episodes",
                   help=f"expert demonstrations to calibrate from (default {DEFAULT_DEMOS}; cached). The alarm "
                   "threshold rests on held-out demo episodes: beta needs at least 1/beta - 1 of them, and 50 "
                   "keep the realised false-alarm rate near beta (see safecontract experiment --help)")
    p.add_argument("--alpha", type=float, default=0.05,
                   help="soft tier: the alpha-conformal box, monitored and never enforced (default 0.05)")
    p.add_argument("--beta", type=float, default=0.05,
                   help="alarm budget: P(a nominal episode alarms) <= beta (default 0.05)")
    p.add_argument("--workers", type=int, default=2,
                   help="episodes run in parallel, and policy-server worker processes (default 2)")
    p.add_argument("--no-camera", dest="camera", action="store_false",
                   help="do not send the robot's camera frames (the recording then has no camera view)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/demo-TIMESTAMP)")
    p.add_argument("--rerun", action="append", default=None, metavar="OUTPUT",
                   help="extra Rerun outputs of the proxy, repeatable: web (live viewer in the browser), "
                   "spawn, connect=URL, save=FILE; the demo always records DIR/rerun.rrd unless 'off'")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="where demonstrations and the learned policy's calibration rollouts are cached "
                   "(default $XDG_CACHE_HOME/safecontract or ~/.cache/safecontract)")
    p.add_argument("--shift", action="append", default=None, metavar="KIND=VALUE",
                   help=shift_help("one more world (repeatable). The learned-policy demo tests the policy in each "
                                   f"(default {DEFAULT_SHIFT}); with --synthetic, after the usual runs, the nominal "
                                   "expert and every source run again, same seeds and proxy, in the shifted world, and "
                                   "the summary gives their success there (default: none)."))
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

    from safecontract.lab.demo import DEFAULT_EPISODES, DemoOptions, run_demo
    from safecontract.lab.demo_learned import DEFAULT_TEST_EPISODES
    from safecontract.lab.stack import absolute_local_spec

    learned = args.task == "pusht" and not args.synthetic and not args.profiles and not args.policy_server
    if args.checkpoint and not learned:
        print("error: --checkpoint runs the learned-policy demo: PushT, without --synthetic, --profile or "
              "--policy-server (give a checkpoint to those with --profile DIR)", file=sys.stderr)
        return 2
    if learned:
        from safecontract.lab.demo_learned import DEFAULT_CHECKPOINT
        from safecontract.lab.demo_sources import is_checkpoint

        folder = Path(args.checkpoint).expanduser() if args.checkpoint else DEFAULT_CHECKPOINT
        if not is_checkpoint(folder):
            print(f"error: {folder} is not a LeRobot checkpoint folder (config.json + model.safetensors)"
                  + ("" if args.checkpoint else "; the shipped one is missing from this copy: run with --synthetic, "
                     "or give --checkpoint DIR"), file=sys.stderr)
            return 2
    if args.episodes is None:
        args.episodes = DEFAULT_TEST_EPISODES if learned else DEFAULT_EPISODES
    if learned and args.calibration_episodes < 5:
        print("error: --calibration-episodes must be >= 5 (the policy alarm's cross-fitting has 5 folds)",
              file=sys.stderr)
        return 2
    if not 0 < args.policy_beta < 1:
        print("error: --policy-beta must be in (0, 1)", file=sys.stderr)
        return 2
    if args.episodes < 1 or args.workers < 1 or args.demo_episodes < 2:
        print("error: --episodes and --workers must be >= 1 and --demos >= 2", file=sys.stderr)
        return 2
    if not (0 < args.alpha < 1 and 0 < args.beta < 1):
        print("error: --alpha and --beta must be in (0, 1)", file=sys.stderr)
        return 2
    if args.nominal_episodes < 0:
        print("error: --nominal-episodes must be >= 0", file=sys.stderr)
        return 2
    from safecontract.clients.shifts import parse_shifts

    try:
        shifts = parse_shifts(args.shift, args.task)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    opts = DemoOptions(out=args.out, task=args.task, episodes=args.episodes, nominal_episodes=args.nominal_episodes,
                       seed=args.seed,
                       profiles=[absolute_local_spec(p) for p in args.profiles] if args.profiles else None,
                       demo_episodes=args.demo_episodes, workers=args.workers,
                       mode=args.mode, alpha=args.alpha, beta=args.beta, policy_server=args.policy_server,
                       rerun=_rerun_outputs(args.rerun), camera=args.camera, cache_dir=args.cache_dir,
                       quiet=args.quiet, shifts=[str(s) for s in shifts], synthetic=args.synthetic,
                       checkpoint=str(Path(args.checkpoint).expanduser().resolve()) if args.checkpoint else None,
                       calibration_episodes=args.calibration_episodes, policy_beta=args.policy_beta)
    try:
        return run_demo(opts)
    except KeyboardInterrupt:
        print("\ndemo interrupted: every process was stopped", file=sys.stderr)
        return 130
