"""``safecontract proxy``: the runtime safety proxy between a robot and its policy server."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Any

HELP = "run the safety proxy (openpi WebSocket relay + REST API)"

EPILOG = """\
The robot connects to ws://HOST:PORT (any path) exactly as it would to the openpi policy server;
every action chunk is checked and enforced against the contract, and answered in the same protocol
with a "safety" report added. REST API and OpenAPI docs: http://HOST:PORT/docs

Contract: --contract NAME uses the latest version stored under NAME at the moment each robot
connects (PUT /v1/contracts/NAME or POST /v1/contracts/NAME/calibrate); --contract FILE.json uses a
file. Without --contract the proxy runs MONITOR-ONLY (nothing is enforced except NaN/Inf/shape
holds) and says so loudly.

Watchdog: an upstream that does not answer within --upstream-timeout (its first answer on a
connection: --first-upstream-timeout, for model warm-up), disconnects or sends an invalid answer
makes the proxy answer with a hold (last safe action repeated) and LATCH: holds continue, without
contacting the upstream, until POST /v1/sessions/ID/reset. An upstream ERROR (openpi's traceback
text frame) is a hold for the request in flight, then that error on the robot's next request (text
frame, close 1011), as without the proxy; --hold-on-upstream-error keeps holding instead.

openpi behaviour: a robot that arrives before its policy server is accepted and waits (up to
--upstream-wait s) for the upstream's metadata, as openpi's client waits for a loading server.
/healthz answers OK to any method (liveness, like openpi); GET /readyz is 200 only while the upstream
answers its /healthz. proxy_timing: upstream_ms, guard_ms, total_ms and added_ms (received ->
response built), prev_total_ms / prev_added_ms (the previous request, encode and send included).

Security: binds 127.0.0.1 by default. POST/PUT/DELETE need 'Authorization: Bearer TOKEN' (or
'Api-Key TOKEN'); the token comes from --token or, better (not visible in ps), the environment
variable SAFECONTRACT_TOKEN. Without a token those endpoints answer 403 unless
--insecure-no-token is given; a request without the token is refused from its headers, before any
of its body is read. --require-robot-token makes the WebSocket side require openpi's
'Authorization: Api-Key TOKEN' header (WebsocketClientPolicy(api_key=TOKEN)); listening beyond
loopback (--host 0.0.0.0) implies it, unless --insecure-no-robot-token says otherwise.

Limits: robot and upstream frames are decoded with bounded work (at most --max-frame-bytes, and
limits on maps, arrays and items per frame); REST bodies have per-endpoint limits (413) and
timeouts (408).

Storage: SQLite at --db (default $SAFECONTRACT_DB, else $XDG_DATA_HOME/safecontract/safecontract.db,
i.e. ~/.local/share/safecontract/safecontract.db): contracts with version history and the audit log,
which keeps at most --audit-max-rows rows and --audit-max-age-days days (0 = unbounded). Sessions a
killed proxy left open are closed (reason "restart") when a proxy starts on the database.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    from safecontract.proxy.enforcement.modes import mode_names
    from safecontract.proxy.service.config import config_default, default_db_path

    d = config_default  # every default below lives once, in ProxyConfig
    p = subparsers.add_parser(
        "proxy", help=HELP, description=HELP, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--upstream", required=True, metavar="URL", help="policy server, ws://HOST:PORT")
    p.add_argument("--openvla-upstream", metavar="URL",
                   help="an OpenVLA-style server, http://HOST:PORT (deploy.py: POST /act): enables POST /act here")
    p.add_argument("--host", default=d("host"), help="listen address (default %(default)s)")
    p.add_argument("--port", type=int, default=d("port"), help="listen port (default %(default)s; 0 = any free port)")
    p.add_argument("--contract", metavar="NAME_OR_FILE", help="stored contract name or contract JSON file")
    p.add_argument("--mode", choices=mode_names(), default=d("mode"), help="enforcement mode (default %(default)s)")
    p.add_argument("--exec-steps", type=int, metavar="K", default=d("exec_steps"),
                   help="steps of each chunk the robot executes (default: all)")
    p.add_argument("--upstream-timeout", type=float, default=d("upstream_timeout"), metavar="S",
                   help="watchdog deadline per chunk (default %(default)s s)")
    p.add_argument("--first-upstream-timeout", type=float, default=d("first_upstream_timeout"), metavar="S",
                   help="deadline of the first answer of each upstream connection (default %(default)s s)")
    p.add_argument("--upstream-wait", type=float, default=d("upstream_wait"), metavar="S",
                   help="how long a robot that arrives before its upstream waits for it "
                        "(default %(default)s s; 0 = refuse it with 503)")
    p.add_argument("--hold-on-upstream-error", action="store_true",
                   help="on an upstream error keep answering holds until a REST reset (default: relay the error)")
    p.add_argument("--samples", type=int, default=d("samples"), metavar="N",
                   help="sample dispersion: ask the policy for N answers to each observation (N - 1 extra upstream "
                        "connections per robot, in parallel); the robot gets the first, enforced as with 1; the "
                        "spread is reported per chunk (safety.samples) and monitored (sample_dispersion_*). "
                        "1..16; a contract's metadata.samples wins (default %(default)s = off)")
    p.add_argument("--samples-wait", type=float, default=d("samples_wait"), metavar="S",
                   help="after the robot's own answer, wait at most S seconds for the extra samples (later ones are "
                        "counted missing; the robot never waits longer) (default %(default)s)")
    p.add_argument("--upstream-connect-timeout", type=float, default=d("upstream_connect_timeout"), metavar="S",
                   help="upstream connect deadline (default %(default)s s)")
    p.add_argument("--hold-horizon", type=int, default=d("hold_horizon"), metavar="H",
                   help="hold chunk length before any chunk was seen "
                        "(default %(default)s, or the upstream metadata's action_horizon)")
    p.add_argument("--token", metavar="T", help="API token (default: $SAFECONTRACT_TOKEN)")
    p.add_argument("--require-robot-token", action="store_true",
                   help="robots must send 'Authorization: Api-Key TOKEN' (implied when --host is not loopback)")
    p.add_argument("--insecure-no-robot-token", action="store_true",
                   help="with --host beyond loopback, still serve robots that send no token")
    p.add_argument("--insecure-no-token", action="store_true",
                   help="allow POST/PUT/DELETE without a token (local development only)")
    p.add_argument("--db", metavar="PATH", help=f"SQLite database (default {default_db_path()})")
    p.add_argument("--audit-max-rows", type=int, default=d("audit_max_rows"), metavar="N",
                   help="audit rows kept, oldest deleted first (default %(default)s; 0 = unbounded)")
    p.add_argument("--audit-max-age-days", type=float, default=d("audit_max_age_days"), metavar="D",
                   help="audit rows older than this are deleted (default %(default)s; 0 = unbounded)")
    p.add_argument("--record-rollouts", action="store_true",
                   help="store every chunk's raw actions and observation values (the contract's state_key, what "
                        "its fitted families read, and --record-observation keys) per session and episode, so that "
                        "POST /v1/contracts/NAME/calibrate-policy/sessions can calibrate a policy alarm on the "
                        "sessions robots posted outcomes for (default: off)")
    p.add_argument("--record-observation", action="append", default=[], metavar="KEY", dest="rollout_keys",
                   help="one more observation value recorded with --record-rollouts (repeatable), e.g. "
                        "observation.environment_state")
    p.add_argument("--max-frame-bytes", type=int, default=d("max_frame_bytes"), metavar="B",
                   help="largest robot frame; larger ones get openpi's error (text, close 1011) "
                        "(default %(default)s)")
    p.add_argument("--max-upstream-frame-bytes", type=int, default=d("max_upstream_frame_bytes"), metavar="B",
                   help="largest policy-server answer or metadata frame (default %(default)s)")
    p.add_argument("--body-idle-timeout", type=float, default=d("body_idle_timeout"), metavar="S",
                   help="a REST body that sends nothing for this long is refused with 408 (default %(default)s s)")
    p.add_argument("--log-level", default=d("log_level"), choices=["critical", "error", "warning", "info", "debug"])
    from safecontract.dashboard.cli_args import add_rerun_arguments

    add_rerun_arguments(p)  # --rerun web|spawn|connect|save: the live dashboard on the proxy's events
    p.set_defaults(func=run)


def _dashboard_plugin(args: argparse.Namespace):  # -> Plugin
    """Start the Rerun sink (if --rerun was given) on the service's EventBus at startup."""

    def plugin(service):  # type: ignore[no-untyped-def]
        from safecontract.dashboard.cli_args import start_sink_from_args
        from safecontract.proxy.contract.model import Contract

        def resolve(name: str | None, version: int | None) -> Contract | None:
            if name is None:
                return None
            record = service.store.get_contract(name, version)
            return Contract.from_dict(record.body) if record is not None else None

        sink = start_sink_from_args(args, service.bus, app_id="safecontract-proxy", contract_resolver=resolve)
        return sink.close if sink is not None else None

    return plugin


def doors_from_args(args: argparse.Namespace) -> tuple[Any, ...]:
    """The config sections of the front doors the flags enable: openpi's always, OpenVLA's with
    ``--openvla-upstream`` (raises ValueError for a bad URL)."""
    from safecontract.proxy.service.transports.openpi_ws import OpenpiWsConfig
    from safecontract.proxy.service.transports.openvla_rest import OpenvlaRestConfig

    doors: list[Any] = [OpenpiWsConfig()]
    if args.openvla_upstream is not None:
        doors.append(OpenvlaRestConfig(upstream=args.openvla_upstream))
    return tuple(doors)


def run(args: argparse.Namespace) -> int:
    from safecontract.proxy.service.config import TOKEN_ENV, ProxyConfig, default_db_path
    from safecontract.proxy.service.server import serve

    logging.basicConfig(
        level=getattr(logging, args.log_level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    token = args.token or os.environ.get(TOKEN_ENV) or None
    try:
        config = ProxyConfig(
            upstream=args.upstream,
            doors=doors_from_args(args),
            host=args.host,
            port=args.port,
            contract=args.contract,
            mode=args.mode,
            exec_steps=args.exec_steps,
            upstream_timeout=args.upstream_timeout,
            upstream_connect_timeout=args.upstream_connect_timeout,
            first_upstream_timeout=args.first_upstream_timeout,
            upstream_wait=args.upstream_wait,
            hold_on_upstream_error=args.hold_on_upstream_error,
            samples=args.samples,
            samples_wait=args.samples_wait,
            hold_horizon=args.hold_horizon,
            token=token,
            require_robot_token=args.require_robot_token,
            insecure_no_robot_token=args.insecure_no_robot_token,
            insecure_no_token=args.insecure_no_token,
            audit_max_rows=args.audit_max_rows,
            audit_max_age_days=args.audit_max_age_days,
            record_rollouts=args.record_rollouts,
            rollout_keys=tuple(args.rollout_keys),
            max_frame_bytes=args.max_frame_bytes,
            body_idle_timeout=args.body_idle_timeout,
            max_upstream_frame_bytes=args.max_upstream_frame_bytes,
            db_path=args.db or default_db_path(),
            log_level=args.log_level,
        )
        serve(config, ready_stream=sys.stdout, plugins=[_dashboard_plugin(args)])
    except ValueError as exc:
        print(f"safecontract proxy: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"safecontract proxy: error: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    return 0
