"""`safecontract sweep EXPERIMENT_DIR`: how alpha and beta move a finished experiment's alarms."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a comma list of numbers, got {text!r}") from exc
    if not values or any(not 0.0 < v < 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"every value must be in (0, 1), got {text!r}")
    return values


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="replay a finished experiment's monitor-mode runs under contracts at several alpha/beta",
        description=(
            "Recalibrate the experiment's own demos at every (alpha, beta) (same envelope, state key and "
            "seed as its REST calibration) and replay the recorded raw actions of every 'none' run (proxy "
            "in monitor mode) through a monitor-mode guard. Exact for 'none': monitor mode never changes an "
            "action, so the raw actions do not depend on the contract. Enforcement does not depend on alpha "
            "or beta (the hard tier is fitted without them). Prints a markdown table; --json the full result."
        ),
    )
    p.add_argument("experiment", help="folder written by `safecontract experiment`")
    p.add_argument("--alpha", type=_floats, default=[0.01, 0.05, 0.1], help="comma list (default 0.01,0.05,0.1)")
    p.add_argument("--beta", type=_floats, default=[0.01, 0.05, 0.1, 0.2],
                   help="comma list (default 0.01,0.05,0.1,0.2)")
    p.add_argument("--json", metavar="FILE", help="also write the full result as JSON to FILE")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from safecontract.lab.sweep import format_sweep, sweep_experiment

    try:
        result = sweep_experiment(Path(args.experiment), args.alpha, args.beta)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"task {result['task']}, {result['demos']} demos; replayed 'none' runs of: {', '.join(result['policies'])}")
    print(format_sweep(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0
