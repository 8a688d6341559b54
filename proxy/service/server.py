"""Running the proxy: in the foreground (CLI), in a background thread, or as a child process.

- ``serve(config)``: what ``safecontract proxy`` runs (blocks; Ctrl-C / SIGTERM stop it).
- ``ProxyServer(config).start()``: in-process, on a background thread with its own event loop;
  ``port=0`` binds a free port and ``.port`` tells which (tests, demo, benchmarks).
- ``ProxyProcess.spawn(args)``: ``python -m safecontract proxy ... --port 0`` as a child process;
  waits for its ready line and returns the bound port (tests that SIGKILL the proxy).

All use uvicorn for HTTP, with the robot WebSocket upgrades handed to the front door that declares
the hook (``ws=app.state.robot_ws_protocol``: the openpi door's websockets asyncio protocol, not
ASGI; app.py), and a socket bound *before* uvicorn starts, so port 0 works and the port is known
without parsing logs. A door with a server of its own starts and stops in the app's lifespan.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import IO, Any

import uvicorn

from safecontract.proxy.service.config import ProxyConfig

READY_PREFIX = "SAFECONTRACT_PROXY_READY "


def bind_socket(host: str, port: int) -> socket.socket:
    """A bound TCP socket (IPv4 or IPv6 by the host's form); uvicorn calls listen()."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(False)
    return sock


def _uvicorn_config(app: Any, config: ProxyConfig, *, log_config: Any, access_log: bool) -> uvicorn.Config:
    return uvicorn.Config(
        app,
        host=config.host,
        port=config.port,
        # Robots: at an upgrade uvicorn hands the socket to the door that took the hook (the openpi
        # door serves it on the websockets asyncio protocol), on the REST port; no such door: none.
        ws=app.state.robot_ws_protocol or "none",
        # Twice our own frame limit, so a frame over --max-frame-bytes gets openpi's error shape from
        # the validator (text + 1011); only one over twice the limit is closed 1009 by websockets
        # (it will not buffer it).
        ws_max_size=2 * config.max_frame_bytes,
        lifespan="on",
        log_level=config.log_level,
        log_config=log_config,
        access_log=access_log,
        timeout_graceful_shutdown=3,
    )


def serve(config: ProxyConfig, *, ready_stream: IO[str] | None = None, plugins: Sequence[Any] = ()) -> None:
    """Run the proxy in the foreground until interrupted. Prints one ready line when serving."""
    from safecontract.proxy.service.app import create_app

    sock = bind_socket(config.host, config.port)
    app = create_app(config, plugins=plugins)
    gc.collect()  # once, before the app freezes the start-up heap (app.py): nothing garbage is frozen
    server = uvicorn.Server(_uvicorn_config(app, config, log_config=uvicorn.config.LOGGING_CONFIG, access_log=True))
    port = sock.getsockname()[1]

    async def main() -> None:
        async def announce() -> None:
            while not server.started and not server.should_exit:
                await asyncio.sleep(0.01)
            if server.started and ready_stream is not None:
                info = {"host": config.host, "port": port, "pid": os.getpid()}
                ready_stream.write(READY_PREFIX + json.dumps(info) + "\n")
                ready_stream.flush()

        task = asyncio.create_task(announce())
        try:
            await server.serve(sockets=[sock])
        finally:
            task.cancel()

    try:
        asyncio.run(main())
    finally:
        sock.close()


class ProxyServer:
    """The proxy on a background thread (its own event loop). Use as a context manager."""

    def __init__(self, config: ProxyConfig, *, access_log: bool = False, plugins: Sequence[Any] = ()) -> None:
        from safecontract.proxy.service.app import create_app

        self.config = config
        self._sock = bind_socket(config.host, config.port)
        self.port: int = self._sock.getsockname()[1]
        self.app = create_app(config, plugins=plugins)
        # log_config=None: leave the host process's logging alone (pytest, the demo).
        self._server = uvicorn.Server(_uvicorn_config(self.app, config, log_config=None, access_log=access_log))
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def service(self) -> Any:
        return self.app.state.service

    @property
    def http_url(self) -> str:
        host = f"[{self.config.host}]" if ":" in self.config.host else self.config.host
        return f"http://{host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return "ws" + self.http_url[len("http"):]

    def start(self, timeout: float = 15.0) -> ProxyServer:
        def run() -> None:
            try:
                asyncio.run(self._server.serve(sockets=[self._sock]))
            except BaseException as exc:  # noqa: BLE001  (surfaced by start()/stop())
                self._error = exc

        self._thread = threading.Thread(target=run, name=f"safecontract-proxy-{self.port}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self._server.started:
            if self._error is not None or not self._thread.is_alive():
                raise RuntimeError(f"proxy failed to start: {self._error!r}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"proxy did not start within {timeout} s")
            time.sleep(0.01)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                self._server.force_exit = True
                self._thread.join(timeout)
        self._sock.close()

    def __enter__(self) -> ProxyServer:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class ProxyProcess:
    """``safecontract proxy`` as a child process."""

    def __init__(self, proc: subprocess.Popen[str], port: int, log_path: str | None) -> None:
        self.proc = proc
        self.port = port
        self.log_path = log_path

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @classmethod
    def spawn(
        cls,
        args: Sequence[str],
        *,
        env: dict[str, str] | None = None,
        timeout: float = 30.0,
        log_path: str | None = None,
    ) -> ProxyProcess:
        """Start ``python -m safecontract proxy ARGS --port 0`` (unless ARGS has --port); wait until it serves."""
        cmd = [sys.executable, "-m", "safecontract", "proxy", *args]
        if "--port" not in args:
            cmd += ["--port", "0"]
        stderr: Any = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, env={**os.environ, **(env or {})}
        )
        if log_path:
            stderr.close()
        assert proc.stdout is not None
        port_box: list[int] = []

        def read_ready() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                if line.startswith(READY_PREFIX):
                    port_box.append(int(json.loads(line[len(READY_PREFIX):])["port"]))
                    break
            # Keep draining so the child never blocks on a full pipe.
            for _ in proc.stdout:
                pass

        reader = threading.Thread(target=read_ready, daemon=True)
        reader.start()
        deadline = time.monotonic() + timeout
        while not port_box:
            if proc.poll() is not None:
                raise RuntimeError(f"proxy exited with code {proc.returncode} before serving (log: {log_path})")
            if time.monotonic() > deadline:
                proc.kill()
                proc.wait()
                raise TimeoutError(f"proxy did not report ready within {timeout} s (log: {log_path})")
            time.sleep(0.02)
        return cls(proc, port_box[0], log_path)

    def terminate(self, timeout: float = 10.0) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def kill(self) -> int:
        """SIGKILL: no shutdown hooks, no final flush (what the persistence test wants)."""
        self.proc.kill()
        return self.proc.wait()


logging.getLogger("safecontract.proxy").addHandler(logging.NullHandler())
