"""The `safecontract` command line.

Each subcommand lives in `safecontract.commands.<module>` and exposes `register(subparsers)`, which
adds its parser and sets `func`. Heavy imports (uvicorn, gym, torch, rerun) happen inside `func`, so
`safecontract --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from typing import Any

from safecontract._version import __version__

# Order is the order shown in --help.
COMMAND_MODULES: tuple[str, ...] = (
    "demo",
    "proxy",
    "policy_server",
    "sim",
    "record_demos",
    "train",
    "calibrate",
    "calibrate_policy",
    "select",
    "experiment",
    "sweep",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="safecontract",
        description=(
            "A runtime safety proxy for robot policies: calibrated contracts (split-conformal bounds, "
            "velocity limits), enforcement, black-box health monitors, CUSUM alarms, live Rerun view."
        ),
        epilog="Run 'safecontract COMMAND --help' for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"safecontract {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"safecontract.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"safecontract.commands.{name}":
                continue  # command not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    # SIGTERM (kill, a job scheduler, a container stop) unwinds like Ctrl-C, so that the `with` blocks
    # of a command stop what it started (an experiment's policy server and proxies, a demo's workers)
    # instead of leaving them running. Commands that handle SIGTERM themselves (proxy, policy-server,
    # train) install their own handler over this one.
    previous = None
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        print("terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return int(rc or 0)


class _Terminated(BaseException):
    """SIGTERM arrived: a BaseException, so that no ``except Exception`` on the way swallows it."""


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    # Once: a second SIGTERM must not cut the clean-up short (SIGKILL still ends everything).
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise _Terminated()


if __name__ == "__main__":
    sys.exit(main())
