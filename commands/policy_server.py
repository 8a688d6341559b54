"""`safecontract policy-server --policy NAME_OR_PATH`: an openpi-protocol policy server."""

from __future__ import annotations

import argparse
import functools
import os
import sys

_DESCRIPTION = """\
Serve a chunk policy over openpi's WebSocket protocol (binary msgpack frames, metadata frame
first, one response per observation, GET /healthz), so that openpi clients, the SafeContract
proxy and the simulated robots can query it.

POLICY is a spec: BASE[+FAULT[:KEY=VALUE]...]...
  BASE   sine | hold                scripted test policies (smooth sinusoid / constant hold)
         pusht-expert | aloha-expert scripted experts
         PATH                        a LeRobot checkpoint folder (save_pretrained: ACT, Diffusion, VQ-BeT...)
         owner/name                  a Hugging Face Hub id (needs the network or the HF cache;
                                     HF_HUB_OFFLINE=1 is respected)
         package.module:Class        your own ChunkPolicy class
  FAULT  synthetic fault profiles, applied left to right (not models of real architectures):
         quantize  snap to a grid codebook (jumps)          [step, step_rel=0.125]
         lag       low-pass, sluggish                        [alpha=0.15]
         stall     freezes, smooth but stuck                 [p=0.03, steps=25, speed=1.0]
         chunk     stale open-loop chunks (boundary jumps)   [every=3]
         noise     Gaussian noise                            [sigma, sigma_rel=0.03, spread=0]
         spike     rare large jumps                          [p=0.01, mag, mag_rel=0.5, width=1]
         nan       rare non-finite bursts                    [p=0.01, length=3, value=nan|inf|mix, joints=one|all]
         slow      added latency per chunk                   [ms=200, jitter_ms=0]
         drop      disconnect after N chunks                 [after=20, mode=close|abort]
         Magnitudes (sigma, mag, step) are env units; the *_rel defaults are fractions of the
         policy's action range (metadata action_low/high, else the first chunk's range).
"""

_EPILOG = """\
examples:
  safecontract policy-server --policy pusht-expert --port 8000
  safecontract policy-server --policy pusht-expert+quantize+stall --seed 3
  safecontract policy-server --policy sine --horizon 50 --fault noise:sigma=25,spike:p=0.02
  safecontract policy-server --policy ./checkpoints/act_pusht --horizon 8
  safecontract policy-server --policy pusht-expert --policy pusht-expert+noise:sigma=25
      (one server, two policies: ws://127.0.0.1:8000/pusht-expert+noise:sigma=25 ...)

An observation may carry "reset": true (and "seed": int) to reset the policy at an episode start.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "policy-server",
        help="serve a scripted, LeRobot or fault-injected policy over the openpi protocol",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--policy", required=True, action="append", metavar="NAME_OR_PATH",
                   help="policy spec (see above). Repeat to serve several policies from one server: "
                   "each is served at ws://HOST:PORT/SPEC, and the first also at /")
    p.add_argument("--shared-instance", action="store_true",
                   help="serve every connection from ONE policy instance (calls serialised). Default: "
                   "a fresh instance per connection, so concurrent robots never share episode state; "
                   "use this for large checkpoints that are slow to load, with one robot at a time")
    p.add_argument("--processes", type=int, default=1, metavar="N",
                   help="host the per-connection policies in N worker processes (default 1: in the server "
                   "process). Inference runs in threads, so CPU-bound policies of concurrent robots (the "
                   "scripted experts plan in Python) share one core unless N > 1")
    p.add_argument("--host", default="127.0.0.1",
                   help="bind address (default 127.0.0.1; use 0.0.0.0 to accept remote robots)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 picks a free one)")
    p.add_argument("--fault", default=None, metavar="LIST",
                   help="fault profiles to add, e.g. 'quantize,stall' or 'noise:sigma=25+slow:ms=50'")
    p.add_argument("--seed", type=int, default=None,
                   help="seed for the policy and the fault profiles (the first episode; robots "
                   "re-seed each episode with the observation's 'seed')")
    p.add_argument("--horizon", type=int, default=None,
                   help="action chunk length H (scripted policies) / served prefix (LeRobot)")
    p.add_argument("--executed-steps", type=int, default=None, metavar="K",
                   help="steps of each chunk the robot executes; fault state carries from step K-1 "
                   "(default: the whole chunk)")
    p.add_argument("--device", default=None, help="torch device for LeRobot checkpoints (default cpu)")
    p.add_argument("--api-key", default=os.environ.get("SAFECONTRACT_POLICY_API_KEY"),
                   help="require 'Authorization: Api-Key KEY' on connect "
                   "(default: $SAFECONTRACT_POLICY_API_KEY, unset = no check)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from safecontract.sim_server.policies import make_policy
    from safecontract.sim_server.policy_server import serve

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not 0 <= args.port <= 65535:
        print(f"error: --port must be in [0, 65535], got {args.port}", file=sys.stderr)
        return 2

    if args.processes < 1 or (args.processes > 1 and args.shared_instance):
        print("error: --processes must be >= 1, and 1 with --shared-instance", file=sys.stderr)
        return 2
    pool = None
    if args.processes > 1:
        from safecontract.sim_server.process_pool import ProcessPolicyPool

        pool = ProcessPolicyPool(args.processes)

    def source(spec: str):
        build = functools.partial(make_policy, spec, faults=args.fault, seed=args.seed, horizon=args.horizon,
                                  executed_steps=args.executed_steps, device=args.device)
        if pool is not None:
            return pool.factory(build)
        return build() if args.shared_instance else build

    try:
        sources = [source(spec) for spec in args.policy]
        routes = {f"/{spec}": src for spec, src in zip(args.policy, sources, strict=True)} if len(sources) > 1 else None
        # The server builds one instance per route up front, so a bad spec fails here, not on the
        # first connection.
        serve(sources[0], args.host, args.port, api_key=args.api_key, routes=routes)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. port in use
        print(f"error: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    finally:
        if pool is not None:
            pool.close()
    return 0
