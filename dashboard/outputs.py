"""Where the dashboard goes: output specs and the viewer processes behind them.

Spec forms (several at once; ``--rerun`` is repeatable):

``web``
    An in-process gRPC server bound to 127.0.0.1 (``rr.GrpcServerSink``; it buffers up to
    ``memory_limit`` for late viewers and then drops the oldest data) plus a web viewer served by the
    native ``rerun`` binary with ``--bind 127.0.0.1``. Open the printed URL. The SDK's own
    ``rr.serve_grpc`` / ``rr.serve_web_viewer`` bind 0.0.0.0, so they are not used.
``spawn``
    A native viewer window (``rerun --bind 127.0.0.1 --port P``), connected over gRPC. Like
    ``rr.spawn`` it is detached: it is the user's window and stays open after the proxy exits.
``connect [URL]``
    Stream to an already running viewer or server (default ``rerun+http://127.0.0.1:9876/proxy``).
    The SDK buffers everything it cannot deliver in memory (no limit of its own), so prefer ``web``
    for unattended runs.
``save FILE.rrd``
    Write the recording to a file (flushed and finalised by ``RerunSink.close``).
"""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
LOOPBACK = "127.0.0.1"
OUTPUT_KINDS = ("web", "spawn", "connect", "save")


@dataclass(frozen=True)
class OutputSpec:
    """One output. ``arg``: the URL for connect, the file for save, None otherwise."""

    kind: str
    arg: str | None = None

    @classmethod
    def parse(cls, tokens: str | list[str]) -> OutputSpec:
        """``"web"``, ``"save run.rrd"``, ``["connect", URL]`` -> OutputSpec (ValueError if invalid)."""
        parts = tokens.split() if isinstance(tokens, str) else [t.strip() for t in tokens]
        if not parts or not parts[0]:
            raise ValueError(f"empty Rerun output spec; choose from {', '.join(OUTPUT_KINDS)}")
        kind, rest = parts[0].strip().lower(), [p for p in parts[1:] if p]
        if kind not in OUTPUT_KINDS:
            raise ValueError(f"unknown Rerun output {parts[0]!r}; choose from web, spawn, connect [URL], save FILE.rrd")
        if len(rest) > 1:
            raise ValueError(f"Rerun output {kind!r} takes at most one argument, got {rest}")
        arg = rest[0] if rest else None
        if kind in ("web", "spawn") and arg is not None:
            raise ValueError(f"Rerun output {kind!r} takes no argument (got {arg!r})")
        if kind == "save":
            if arg is None:
                raise ValueError("Rerun output 'save' needs a file name, e.g. --rerun save run.rrd")
            if not arg.endswith(".rrd"):
                raise ValueError(f"Rerun recording file must end in .rrd, got {arg!r}")
        if kind == "connect":
            arg = arg or DEFAULT_CONNECT_URL
            scheme_ok = arg.startswith(("rerun://", "rerun+http://", "rerun+https://"))
            if not scheme_ok or not arg.rstrip("/").endswith("/proxy"):
                raise ValueError(
                    f"Rerun connect URL must look like rerun+http://HOST:PORT/proxy, got {arg!r}"
                )
        return cls(kind, arg)

    def __str__(self) -> str:
        return self.kind if self.arg is None else f"{self.kind} {self.arg}"


def free_port(host: str = LOOPBACK) -> int:
    """A currently free TCP port on host (the OS may hand it out again; used right away)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def rerun_executable() -> str:
    """The native ``rerun`` binary (not the Python wrapper script, whose child survives SIGTERM)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise RuntimeError("the rerun CLI is not installed (pip install 'safecontract[viz]')")
    exe = Path(spec.origin).parent / "rerun"
    if not exe.exists():
        raise RuntimeError(f"rerun binary not found at {exe}")
    return str(exe)


def grpc_url(port: int, host: str = LOOPBACK) -> str:
    return f"rerun+http://{host}:{port}/proxy"


def web_viewer_url(web_port: int, grpc: str, host: str = LOOPBACK) -> str:
    """The URL to open: the web viewer, told which gRPC server to read."""
    return f"http://{host}:{web_port}/?url={quote(grpc, safe='')}"


def web_viewer_command(web_port: int, grpc: str) -> list[str]:
    """Serve only the web viewer (the gRPC server is the sink's), on loopback."""
    return [rerun_executable(), "--serve-web", "--bind", LOOPBACK, "--web-viewer-port", str(web_port), grpc]


def spawn_viewer_command(port: int, memory_limit: str) -> list[str]:
    """A native viewer whose own gRPC server listens on loopback port ``port``."""
    return [rerun_executable(), "--bind", LOOPBACK, "--port", str(port), "--memory-limit", memory_limit,
            "--expect-data-soon"]


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("RERUN_ANALYTICS", "false")  # no telemetry from a safety service's helper processes
    return env


class ViewerProcess:
    """A ``rerun`` child process in its own process group (so stop() also ends anything it started)."""

    def __init__(self, command: list[str], *, detach: bool = False, log_path: Path | None = None) -> None:
        self.command = command
        self.detach = detach
        if log_path is None:
            fd, name = tempfile.mkstemp(prefix="safecontract-rerun-", suffix=".log")
            os.close(fd)
            log_path = Path(name)
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=_child_env(),
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM the process group, SIGKILL after ``timeout_s``. No-op for detached viewers."""
        try:
            if self.detach or self.proc.poll() is not None:
                return
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                return
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout=timeout_s)
        finally:
            self._log.close()
            if not self.detach or self.proc.poll() is not None:  # a live detached viewer keeps its log
                self.log_path.unlink(missing_ok=True)

    def tail(self, n: int = 600) -> str:
        """The end of the process's output (for error messages)."""
        try:
            return self.log_path.read_bytes()[-n:].decode(errors="replace").strip()
        except OSError:
            return ""


def wait_http(url: str, proc: ViewerProcess, timeout_s: float) -> None:
    """Poll ``url`` until it answers 200; raise if the process died or ``timeout_s`` passed."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        if not proc.alive():
            raise RuntimeError(f"rerun web viewer exited with code {proc.proc.returncode}: "
                               f"{' '.join(proc.command)}\n{proc.tail()}")
        try:
            with urllib.request.urlopen(url, timeout=1.0) as resp:  # noqa: S310 (loopback URL we built)
                if resp.status == 200:
                    return
        except (urllib.error.URLError, OSError) as exc:
            last = exc
        time.sleep(0.1)
    raise RuntimeError(f"rerun web viewer did not answer at {url} within {timeout_s:g} s ({last})")


def wait_port(port: int, proc: ViewerProcess, timeout_s: float, host: str = LOOPBACK) -> None:
    """Poll until something accepts TCP connections on host:port (a spawned viewer's gRPC server)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not proc.alive():
            raise RuntimeError(f"rerun viewer exited with code {proc.proc.returncode}: "
                               f"{' '.join(proc.command)}\n{proc.tail()}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"rerun viewer did not listen on {host}:{port} within {timeout_s:g} s")


def open_recording(app_id: str, recording_id: str, outputs: list[OutputSpec], *, grpc_port: int | None,
                   spawn_url: str | None, memory_limit: str) -> Any:
    """A dedicated ``rr.RecordingStream`` (never the global one) with one SDK sink per output.

    ``web`` serves gRPC on loopback ``grpc_port`` (buffering up to ``memory_limit`` for late viewers);
    ``spawn`` streams to the viewer already started at ``spawn_url``; ``save`` creates the file's
    folder. Sends an empty blueprint so a viewer shows the layout before the first session.
    """
    import rerun as rr

    from safecontract.dashboard.blueprint import build_blueprint

    rec = rr.RecordingStream(app_id, recording_id=recording_id, make_default=False, make_thread_default=False)
    sinks: list[Any] = []
    for o in outputs:
        if o.kind == "web":
            assert grpc_port is not None
            sinks.append(rr.GrpcServerSink(LOOPBACK, grpc_port, server_memory_limit=memory_limit))
        elif o.kind == "spawn":
            sinks.append(rr.GrpcSink(spawn_url))
        elif o.kind == "connect":
            sinks.append(rr.GrpcSink(o.arg))
        elif o.kind == "save":
            assert o.arg is not None
            Path(o.arg).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(o.arg))
    rec.set_sinks(*sinks)
    rec.send_blueprint(build_blueprint([]), make_active=True, make_default=True)
    return rec
