"""Command-line wiring of the dashboard: ``--rerun`` options and a one-call start.

Kept free of Rerun imports so ``safecontract --help`` stays fast; the SDK loads in
``start_sink_from_args`` only when an output was asked for.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from safecontract.dashboard.outputs import OutputSpec

if TYPE_CHECKING:
    from safecontract.dashboard.sink import RerunSink
    from safecontract.proxy.service.events import EventBus


class _RerunSpecAction(argparse.Action):
    """Append one validated OutputSpec per ``--rerun KIND [ARG]`` occurrence."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        try:
            spec = OutputSpec.parse(list(values))
        except ValueError as exc:
            parser.error(str(exc))
        specs = list(getattr(namespace, self.dest, None) or [])
        specs.append(spec)
        setattr(namespace, self.dest, specs)


def add_rerun_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--rerun`` (repeatable) and its tuning flags to ``parser``."""
    group = parser.add_argument_group("live dashboard (Rerun)")
    group.add_argument(
        "--rerun",
        dest="rerun",
        action=_RerunSpecAction,
        nargs="+",
        metavar=("{web,spawn,connect,save}", "ARG"),
        default=[],
        help=(
            "Rerun output; repeat for several: 'web' (web viewer on 127.0.0.1, prints the URL), 'spawn' "
            "(native viewer), 'connect [URL]' (running viewer, default rerun+http://127.0.0.1:9876/proxy), "
            "'save FILE.rrd' (recording file). E.g. --rerun web --rerun save run.rrd"
        ),
    )
    group.add_argument("--rerun-web-port", type=int, default=None, metavar="PORT",
                       help="web viewer HTTP port (default: a free port)")
    group.add_argument("--rerun-grpc-port", type=int, default=None, metavar="PORT",
                       help="gRPC port the web viewer reads (default: a free port)")
    group.add_argument(
        "--rerun-memory-limit",
        default="512MiB",
        metavar="SIZE",
        help="buffer of the web output's gRPC server for late viewers / a spawned viewer's memory "
        "(oldest data dropped)",
    )
    group.add_argument(
        "--rerun-queue",
        type=int,
        default=4096,
        metavar="N",
        help="events the dashboard may lag behind before it drops the oldest (never slows the proxy)",
    )


def start_sink_from_args(args: argparse.Namespace, bus: EventBus, app_id: str = "safecontract",
                         **kwargs: Any) -> RerunSink | None:
    """Start a RerunSink for the parsed ``--rerun`` options, or return None when none were given.

    Prints the web viewer URL (to stderr) when there is a web output. ``kwargs`` go to RerunSink
    (e.g. ``contract=`` or ``contract_resolver=`` for the bounds).
    """
    specs: list[OutputSpec] = list(getattr(args, "rerun", None) or [])
    if not specs:
        return None
    from safecontract.dashboard.sink import RerunSink

    sink = RerunSink(
        bus,
        specs,
        app_id=app_id,
        queue_size=getattr(args, "rerun_queue", 4096),
        memory_limit=getattr(args, "rerun_memory_limit", "512MiB"),
        web_port=getattr(args, "rerun_web_port", None),
        grpc_port=getattr(args, "rerun_grpc_port", None),
        **kwargs,
    ).start()
    if sink.web_url:
        print(f"Rerun web viewer: {sink.web_url}", file=sys.stderr, flush=True)
        print(f"Rerun gRPC (native viewer: rerun --connect {sink.grpc_url})", file=sys.stderr, flush=True)
    for path in sink.files:
        print(f"Rerun recording: {path}", file=sys.stderr, flush=True)
    return sink
