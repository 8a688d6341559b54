"""`safecontract select EPISODES.json [--json]`: offline monitor selection."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "select",
        help="rank monitors by how well they predict failure (offline)",
        description=(
            "Rank every monitor by AUROC for predicting failure from labelled episodes, with "
            "percentile-bootstrap 95%% CIs, one-sided Mann-Whitney p-values, Holm correction and a "
            "recommendation. EPISODES.json is the body of POST /v1/monitors/select: "
            '{"episodes": [{"success": true, "actions": [[...]]} | {"success": true, "chunks": [[[...]]], '
            '"executed": [K, ...], "states": [[...]]} | {"success": false, "metrics": {...}}], '
            '"bootstrap": {"resamples": 2000, "seed": 0}}; chunk records let every registered monitor family be '
            "ranked, executed actions alone only those that need nothing more. A run folder of `safecontract sim` / "
            "`safecontract experiment` (with episodes.jsonl) is accepted too (its chunks, without their tails)."
        ),
    )
    p.add_argument("episodes", help="request body JSON file, or a run folder")
    p.add_argument("--json", action="store_true", help="print the response body as JSON")
    p.add_argument("--resamples", type=int, default=None, help="bootstrap resamples (overrides the body)")
    p.add_argument("--seed", type=int, default=None, help="bootstrap seed (overrides the body)")
    p.set_defaults(func=run)


def load_body(path: str) -> dict:
    """The select body from a JSON file, or built from a run folder's episode records."""
    p = Path(path)
    if p.is_dir():
        from safecontract.clients.runfolder import select_body_from_run

        return select_body_from_run(p)
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"{p}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON ({exc})") from None


def run(args: argparse.Namespace) -> int:
    from safecontract.proxy import select_monitors
    from safecontract.proxy.selection.ranking import format_ranking_table

    try:
        body = load_body(args.episodes)
        if args.resamples is not None or args.seed is not None:
            boot = dict(body.get("bootstrap") or {})
            if args.resamples is not None:
                boot["resamples"] = args.resamples
            if args.seed is not None:
                boot["seed"] = args.seed
            body["bootstrap"] = boot
        response = select_monitors(body)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(response, indent=2))
    else:
        print(format_ranking_table(response))
    return 0
