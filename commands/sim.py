"""`safecontract sim TASK --server URL`: run seeded sim episodes against a policy server or the proxy."""

from __future__ import annotations

import argparse
import logging
import sys

from safecontract.clients.shifts import shift_help
from safecontract.clients.tasks import TASKS

TASK_CHOICES = tuple(TASKS)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="run simulated robot episodes against a policy server or the proxy",
        description=(
            "Run N seeded episodes of a simulated robot as an openpi robot client (the real "
            "openpi-client: one WebsocketClientPolicy connection per episode, ActionChunkBroker "
            "executing K steps of each chunk). Point --server at a policy server or at the "
            "SafeContract proxy: the protocol is the same. Episode i uses seed S+i; its first "
            "observation carries reset=True and the seed. Writes a run folder: run.json, "
            "episodes.jsonl (one record per episode) and episodes/NNNNN.npz (raw and executed "
            "actions, per-step safety fields). Rerunning into the same folder resumes."
        ),
        epilog="example: safecontract sim pusht --server ws://127.0.0.1:8000 --episodes 20 --out runs/pusht",
    )
    p.add_argument("task", choices=TASK_CHOICES, help="simulated task")
    p.add_argument("--server", required=True,
                   help="policy server or proxy WebSocket URL (ws://host:port, or host:port)")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0; episode i uses seed+i (default 0)")
    p.add_argument("--exec-steps", type=int, default=None, metavar="K",
                   help="actions executed per chunk (default: the server metadata's action_horizon)")
    p.add_argument("--out", default=None, help="run folder (default runs/sim-TASK-seedS)")
    p.add_argument("--proxy-api", default=None, metavar="URL",
                   help="proxy REST base URL (e.g. http://127.0.0.1:8080): POST each episode's outcome "
                   "to /v1/sessions/{id}/outcome when the proxy's metadata names a session")
    p.add_argument("--api-key", default=None, help="sent as 'Authorization: Api-Key KEY' (openpi-client)")
    p.add_argument("--proxy-token", default=None,
                   help="the proxy's REST token for posting episode outcomes (default: $SAFECONTRACT_TOKEN)")
    p.add_argument("--workers", type=int, default=1,
                   help="episodes run in parallel, each in its own process and connection (default 1)")
    p.add_argument("--save-demos", default=None, metavar="DIR",
                   help="also write the successful episodes as demos to DIR/demos.npz (calibration format; "
                   "the policy's raw actions when the proxy reports them)")
    p.add_argument("--camera", action="store_true",
                   help="send the robot's rendered camera frame with every chunk's observation (PushT: "
                   "'observation.image', ALOHA: 'observation.images.top'), so the proxy's dashboard shows "
                   "what the robot sees; rendered only for the observations the policy is asked with")
    p.add_argument("--shift", action="append", default=None, metavar="KIND=VALUE",
                   help=shift_help("run in a shifted world instead of the in-distribution one (repeatable: one "
                                   "world each; one world writes the run folder as usual, several write "
                                   "OUT/shift-KIND=VALUE/ each). The world's "
                                   "shift is recorded in run.json and every episode record; the policy server "
                                   "and the proxy are not told of it."))
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from safecontract.clients.runfolder import format_summary, load_episode, summarize
    from safecontract.clients.runner import RunConfig
    from safecontract.clients.runner import run as run_episodes
    from safecontract.clients.shifts import parse_shifts
    from safecontract.lab.demos import save_demos

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        shifts = parse_shifts(args.shift, args.task)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    worlds = shifts or [None]  # None: the in-distribution world
    base = args.out or f"runs/sim-{args.task}-seed{args.seed}" + (f"-{shifts[0].slug}" if len(shifts) == 1 else "")
    rc = 0
    for shift in worlds:
        # One world: the run folder is OUT, as without shifts; several: OUT/shift-KIND=VALUE each.
        out = str(Path(base) / shift.slug) if len(worlds) > 1 and shift is not None else base
        cfg = RunConfig(task=args.task, server=args.server, episodes=args.episodes, seed=args.seed, out=out,
                        exec_steps=args.exec_steps, proxy_api=args.proxy_api, workers=args.workers,
                        api_key=args.api_key, proxy_token=args.proxy_token, camera=args.camera,
                        task_kwargs={"shift": str(shift)} if shift is not None else {})
        try:
            records = run_episodes(cfg, progress=not args.no_progress)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        summary = summarize(records)
        world = f" in the shifted world {shift}" if shift is not None else ""
        print(f"{args.task}: {args.episodes} episodes from seed {args.seed} against {args.server}{world}")
        print(format_summary(summary))
        print(f"run folder: {out}")
        if args.save_demos:
            demo_dir = Path(args.save_demos) / (shift.slug if len(worlds) > 1 and shift is not None else "")
            demos = []
            for r in records:
                if r.get("success") and not r.get("error"):
                    arrays = load_episode(out, int(r["index"]))
                    if len(arrays["raw_actions"]):
                        demos.append(arrays["raw_actions"])
            if demos:
                path = save_demos(demo_dir / "demos.npz", demos)
                print(f"demos: {len(demos)} successful episodes -> {path}")
            else:
                print("demos: no successful episode, nothing written", file=sys.stderr)
        if summary["errors"] >= max(1, summary["episodes"]):
            rc = 1
    return rc
