"""`safecontract calibrate DEMOS --out CONTRACT.json`: offline calibration of a two-tier contract and its alarm.

DEMOS is a demo file (.npz / .json) or a LeRobotDataset folder (``meta/info.json``; its ``action``
feature, episodes split by ``episode_index``; formats.load_episodes).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate a contract from demonstration episodes (offline)",
        description=(
            "Calibrate a two-tier safety contract from demonstrations. HARD tier (enforced by clip/scale/"
            "reject): the robot envelope (--envelope) and velocity/acceleration limits at 1.5x the largest "
            "per-episode peak, which demonstrations essentially never touch. SOFT tier (monitored only, never "
            "changes an action): the split-conformal box mu +/- q*sigma at level alpha and percentile rate "
            "limits. ALARM: a CUSUM of soft-tier evidence whose threshold is a conformal quantile over held-out "
            "demonstration episodes, so P(a nominal episode alarms) <= beta. Prints both tiers, how often "
            "held-out demos touch each, the alarm's guarantee, and writes the contract (schema v2)."
        ),
    )
    p.add_argument("demos", help="demonstrations: .npz (one (T, D) array per episode), .json "
                   '({"episodes": [{"actions": [[...], ...]}, ...]}), or a LeRobotDataset folder (meta/info.json; '
                   "actions from its 'action' feature, episodes by episode_index)")
    p.add_argument("--out", required=True, help="where to write the contract JSON")
    p.add_argument("--name", default=None, help="contract name (default: the output file's stem)")
    p.add_argument("--alpha", type=float, default=0.05, help="soft tier miscoverage level (default 0.05)")
    p.add_argument("--beta", type=float, default=0.05,
                   help="target probability that a nominal episode alarms (default 0.05; needs >= 1/beta - 1 "
                   "demonstration episodes for the guarantee)")
    p.add_argument("--state-key", default=None,
                   help="observation key holding the robot's current position in action units (e.g. "
                   "observation.state): a fault before any executed action holds there instead of failing. "
                   "Default: observation.state for a LeRobotDataset that has it with the action's shape, else none; "
                   "--state-key '' for none")
    p.add_argument("--cal-fraction", type=float, default=0.8,
                   help="fraction of episodes used for calibration; the rest is holdout (default 0.8)")
    p.add_argument("--velocity-percentile", type=float, default=99.0,
                   help="percentile of |within-episode deltas| for velocity limits (default 99)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episode split (default 0)")
    p.add_argument("--envelope", default=None,
                   help="robot profile JSON with 'lower'/'upper' (and optional 'joint_names'): "
                   "calibrated bounds never exceed it")
    p.add_argument("--json", action="store_true", help="print the report as JSON instead of a table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from safecontract.formats import is_lerobot_dataset, lerobot_state_key, load_episodes
    from safecontract.proxy.guard import calibrate_contract as calibrate  # + monitor thresholds

    try:
        episodes = load_episodes(args.demos)
        state_key = args.state_key
        if state_key is None and is_lerobot_dataset(args.demos):
            state_key = lerobot_state_key(args.demos)
        envelope = None
        joint_names = None
        if args.envelope:
            prof = json.loads(Path(args.envelope).read_text())
            envelope = (np.asarray(prof["lower"], float), np.asarray(prof["upper"], float))
            joint_names = prof.get("joint_names")
        name = args.name or Path(args.out).stem
        contract, report = calibrate(
            episodes,
            alpha=args.alpha,
            beta=args.beta,
            state_key=state_key or None,
            cal_fraction=args.cal_fraction,
            velocity_percentile=args.velocity_percentile,
            seed=args.seed,
            envelope=envelope,
            joint_names=joint_names,
            name=name,
        )
    except (ValueError, KeyError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    contract.to_json(args.out)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.format_table())
        print(f"\ncontract '{contract.name}' ({contract.dim} joints) written to {args.out}")
    return 0
