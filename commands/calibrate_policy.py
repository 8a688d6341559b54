"""`safecontract calibrate-policy CONTRACT.json RUN_DIR... --out NEW.json`: the alarm calibrated on a policy's own
rollouts (proxy/alarm/policy_alarm.py), offline, from run folders (``safecontract sim`` / ``experiment`` output), or
with ``--store DB --policy NAME`` from the sessions a proxy recorded (``safecontract proxy --record-rollouts``).

The same calibration as ``POST /v1/contracts/{name}/calibrate-policy`` (which takes the rollouts as chunk records):
every monitor's threshold from the rollouts' per-episode maxima (a conformal quantile at --beta), on the
successes, or on all of them when the successes are too few (said in a warning); the fitted families
(observation novelty, dynamics consistency) cross-fitted on them; the chosen --monitor raises the alarm.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-policy",
        help="calibrate a contract's alarm on a policy's own rollouts (run folders, offline)",
        description=__doc__.split("\n\n", 1)[1].strip() + (
            " Only in-distribution rollouts count: episodes recorded in a --shift world, or that ended with an "
            "infrastructure error, are left out (and counted). Episodes must carry their observations "
            "(run folders written by this version record them: obs_<key>)."),
    )
    p.add_argument("contract", help="the contract JSON to extend (e.g. from `safecontract calibrate`)")
    p.add_argument("runs", nargs="*", help="run folders of the policy's in-distribution rollouts")
    p.add_argument("--store", metavar="DB", default=None,
                   help="instead of run folders: a proxy's SQLite database, whose recorded sessions of --policy "
                        "(proxy --record-rollouts; the episodes robots posted an outcome for) are the rollouts")
    p.add_argument("--since", type=float, default=0.0, metavar="UNIX_S",
                   help="with --store: only sessions recorded at or after this time (default: all)")
    p.add_argument("--limit", type=int, default=1000, help="with --store: the newest N episodes (default 1000)")
    p.add_argument("--out", required=True, help="where to write the contract with its policy alarm")
    p.add_argument("--policy", default=None,
                   help="the policy the rollouts are of (its server metadata name; default: the one policy that "
                        "served every episode, an error when there were several)")
    p.add_argument("--monitor", default="dynamics_residual",
                   help="the metric that raises the alarm (default dynamics_residual, the strongest signal of "
                        "docs/results/failure-prediction/)")
    p.add_argument("--beta", type=float, default=0.1,
                   help="target probability that a new successful in-distribution episode alarms (default 0.1)")
    p.add_argument("--fallback", choices=("all", "none"), default="all",
                   help="too few successes: rest on all in-distribution rollouts (all, default) or stay on the "
                        "successes (none: the thresholds may be infinite)")
    p.add_argument("--folds", type=int, default=5, help="cross-fitting folds (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fitted families' subsampling (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from safecontract.clients.runfolder import load_episode, read_index
    from safecontract.lab.experiment.detection import episode_views, observation_keys
    from safecontract.proxy.alarm.policy_alarm import calibrate_policy_alarm, with_policy_alarm
    from safecontract.proxy.contract.model import Contract
    from safecontract.proxy.monitors.config import MonitorConfig

    try:
        contract = Contract.load(args.contract)
    except (OSError, ValueError) as exc:
        print(f"error: cannot read the contract {args.contract}: {exc}", file=sys.stderr)
        return 2
    if bool(args.runs) == bool(args.store):
        print("error: give run folders or --store DB (one of them)", file=sys.stderr)
        return 2
    if args.store:
        return _from_store(args, contract)
    records, skipped = [], {"shifted": 0, "errored": 0, "other policy": 0}
    served: set[str] = set()
    for run_dir in args.runs:
        index = read_index(run_dir)
        if not index:
            print(f"error: {run_dir} holds no episodes (episodes.jsonl)", file=sys.stderr)
            return 2
        for i, rec in sorted(index.items()):
            if rec.get("error"):
                skipped["errored"] += 1
            elif rec.get("shift"):
                skipped["shifted"] += 1
            else:
                served.add(str(rec.get("server_policy")))
                records.append((Path(run_dir), i, rec))
    policy = args.policy
    if policy is None:
        if len(served) != 1:
            print(f"error: the episodes were served by {sorted(served)}: name one with --policy", file=sys.stderr)
            return 2
        policy = served.pop()
    kept = [(d, i, r) for d, i, r in records if str(r.get("server_policy")) == policy]
    skipped["other policy"] = len(records) - len(kept)
    if len(kept) < args.folds:
        print(f"error: {len(kept)} in-distribution rollouts of {policy!r}; --folds {args.folds} needs at least as "
              "many", file=sys.stderr)
        return 2
    arrays = [load_episode(d, i) for d, i, _ in kept]
    keys = observation_keys(arrays)
    if not keys:
        print("error: the rollouts carry no observations (obs_observation.*): record them with this version",
              file=sys.stderr)
        return 2
    views = [episode_views(a, keys, contract.state_key) for a in arrays]
    config = MonitorConfig.from_dict(contract.metadata["monitors"]) if "monitors" in contract.metadata \
        else MonitorConfig()
    try:
        lengths = [int(np.asarray(a["raw_actions"]).shape[0]) for a in arrays]
        alarm, params = calibrate_policy_alarm(
            views, [bool(r["success"]) for _, _, r in kept], lengths, config, contract.dim, keys,
            monitor=args.monitor, beta=args.beta, fallback=args.fallback, policy=policy, folds=args.folds,
            seed=args.seed)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with_policy_alarm(contract, alarm, params).to_json(args.out)
    cal = alarm.calibration
    print(f"policy {policy!r}: {len(kept)} in-distribution rollouts ({cal.n_successes} successes); left out: "
          + ", ".join(f"{n} {why}" for why, n in skipped.items()))
    print(f"thresholds rest on {cal.calibrated_on} (n = {cal.n_episodes}, rank {cal.rank}); P(a new exchangeable "
          f"episode alarms) <= {cal.guarantee:.3f} at beta = {cal.beta:g}")
    print(f"alarm: {alarm.monitor} > {alarm.threshold:.6g}; observation keys {', '.join(keys)}")
    for w in cal.warnings:
        print(f"warning: {w}")
    print(f"wrote {args.out}")
    return 0


def _from_store(args: argparse.Namespace, contract: Any) -> int:
    """``--store``: the same calibration as ``POST /v1/contracts/{name}/calibrate-policy/sessions``."""
    from safecontract.proxy.service.jobs import JobError
    from safecontract.proxy.service.policy_body import calibrated_contract, parse_policy_calibration
    from safecontract.proxy.service.store import Store

    if not args.policy:
        print("error: --store needs --policy NAME (the upstream policy whose sessions to use)", file=sys.stderr)
        return 2
    if not Path(args.store).is_file():
        print(f"error: {args.store} is not a file (a proxy's --db)", file=sys.stderr)
        return 2
    store = Store(args.store)
    try:
        episodes, left_out = store.stored_rollouts(args.policy, since=args.since, limit=args.limit)
    finally:
        store.close()
    if not episodes:
        print(f"error: {args.store} holds no recorded episode of {args.policy!r} with an outcome (left out: "
              f"{left_out}); the proxy records them with --record-rollouts", file=sys.stderr)
        return 2
    body = {"policy": args.policy, "episodes": episodes, "monitor": args.monitor, "beta": args.beta,
            "fallback": args.fallback, "folds": args.folds, "seed": args.seed}
    try:
        out, alarm = calibrated_contract(contract.to_dict(), parse_policy_calibration(body, contract.state_key))
    except JobError as exc:
        print(f"error: {exc.detail}", file=sys.stderr)
        return 2
    from safecontract.wire.json_safe import json_safe

    Path(args.out).write_text(json.dumps(json_safe(out, max_array=1 << 20), indent=2))
    print(f"policy {args.policy!r}: {len(episodes)} recorded episodes ({sum(e['success'] for e in episodes)} "
          f"successes) from {args.store}; left out: {left_out}")
    print(f"thresholds rest on {alarm['calibrated_on']} (n = {alarm['n_episodes']}); alarm: {alarm['monitor']} > "
          f"{alarm['threshold']}")
    for w in alarm.get("warnings") or ():
        print(f"warning: {w}")
    print(f"wrote {args.out}")
    return 0
