"""A local stack of real processes: one policy server and one or more proxies, on loopback.

Used by `safecontract demo` and `safecontract experiment`. Every service is a separate
`python -m safecontract ...` process (exactly what a user would run), bound to 127.0.0.1 on a free
port (`--port 0`; the port is read from the process's ready line), with its log in `logs/`. The
stack always shuts down what it started: SIGTERM, then SIGKILL after a grace period, also when the
caller is interrupted (use it as a context manager).

    with LocalStack(run_dir, policies=["pusht-expert", "pusht-expert+noise:sigma=25"],
                    proxies={"clip": ProxySpec(mode="clip", contract="pusht")}) as stack:
        url = stack.robot_url("pusht-expert+noise:sigma=25", proxy="clip")   # ws://127.0.0.1:P/...
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_POLICY_READY = re.compile(r"serving .* on ws://[^:\s]+:(\d+)")
_PROXY_READY_PREFIX = "SAFECONTRACT_PROXY_READY "


@dataclass(frozen=True)
class ProxySpec:
    """One proxy of the stack: enforcement mode, contract name (in the stack's store) and extras."""

    mode: str = "clip"
    contract: str | None = None
    exec_steps: int | None = None
    upstream_timeout: float = 5.0
    extra_args: tuple[str, ...] = ()


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen
    log_path: Path
    port: int | None = None
    lines: list[str] = field(default_factory=list)


def absolute_local_spec(spec: str) -> str:
    """A policy spec that names an existing local folder or file, made absolute; any other spec as is.

    The stack's processes run in their own run folder, so ``./checkpoints/x`` given on the command line
    must be resolved against the caller's working directory before it reaches them.
    """
    path = Path(spec).expanduser()
    return str(path.resolve()) if path.exists() else spec


class StackError(RuntimeError):
    """A service of the stack failed to start (its log tail is in the message)."""


class LocalStack:
    """Policy server (serving `policies` by path) + proxies, as local processes."""

    def __init__(
        self,
        run_dir: str | Path,
        *,
        policies: Sequence[str] | None = None,
        upstream: str | None = None,
        proxies: Mapping[str, ProxySpec] | None = None,
        policy_args: Sequence[str] = (),
        db_path: str | Path | None = None,
        token: str | None = None,
        start_timeout_s: float = 60.0,
        env: Mapping[str, str] | None = None,
    ) -> None:
        """policies: specs served by a policy server we start; or upstream: a running server's URL."""
        if bool(policies) == bool(upstream):
            raise ValueError("give either policies (a policy server is started) or upstream (use a running one)")
        self.run_dir = Path(run_dir)
        self.log_dir = self.run_dir / "logs"
        self.policies = list(policies or [])
        self.upstream = upstream.rstrip("/") if upstream else None
        self.proxies = dict(proxies or {})
        self.policy_args = list(policy_args)
        self.db_path = Path(db_path) if db_path else self.run_dir / "proxy.db"
        self.token = token or secrets.token_urlsafe(24)
        self.start_timeout_s = start_timeout_s
        # One intra-op thread per torch process unless the caller says otherwise: episodes already run in
        # parallel, and on a small shared machine a LeRobot Diffusion policy with torch's default threads
        # took seconds per chunk (past the proxy's 5 s watchdog) instead of ~0.1 s.
        self.env = {"OMP_NUM_THREADS": "1", **os.environ, **(env or {}), "SAFECONTRACT_TOKEN": self.token,
                    "PYTHONUNBUFFERED": "1"}
        self._procs: dict[str, _Proc] = {}

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> LocalStack:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> LocalStack:
        """Start the policy server (if any) and the proxies; returns once all are serving.

        A failure or an interrupt (Ctrl-C, SIGTERM through the CLI) part way stops what was started.
        """
        try:
            return self._start()
        except BaseException:
            self.stop()
            raise

    def _start(self) -> LocalStack:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if self.policies:
            cmd = ["policy-server", "--host", "127.0.0.1", "--port", "0", "--log-level", "WARNING"]
            for spec in self.policies:
                cmd += ["--policy", spec]
            self._spawn("policy-server", cmd + self.policy_args, _POLICY_READY)
            self.upstream = f"ws://127.0.0.1:{self._procs['policy-server'].port}"
        for name, spec in self.proxies.items():
            cmd = ["proxy", "--upstream", str(self.upstream), "--host", "127.0.0.1", "--port", "0",
                   "--mode", spec.mode, "--db", str(self.db_path), "--log-level", "warning",
                   "--upstream-timeout", str(spec.upstream_timeout)]
            if spec.contract:
                cmd += ["--contract", spec.contract]
            if spec.exec_steps:
                cmd += ["--exec-steps", str(spec.exec_steps)]
            self._spawn(f"proxy-{name}", cmd + list(spec.extra_args), None)
        return self

    def stop(self, grace_s: float = 30.0) -> None:
        """Stop every process (SIGTERM, then SIGKILL after grace_s). Idempotent.

        The grace is long because a proxy with a Rerun recording drains its sink and finalises the
        .rrd on SIGTERM (up to ~15 s on a saturated machine: the sink runs at nice +10); a SIGKILL
        before that leaves a recording without its footer. Processes that exit sooner are not waited for.
        """
        procs = list(self._procs.values())[::-1]  # proxies before the policy server
        for p in procs:
            if p.popen.poll() is None:
                p.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in procs:
            try:
                p.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait(5)
        self._procs.clear()

    # ------------------------------------------------------------------ addresses
    def proxy_port(self, proxy: str) -> int:
        port = self._procs[f"proxy-{proxy}"].port
        assert port is not None
        return port

    def api(self, proxy: str) -> str:
        """http://127.0.0.1:PORT of a proxy's REST API."""
        return f"http://127.0.0.1:{self.proxy_port(proxy)}"

    def robot_url(self, policy: str | None = None, *, proxy: str) -> str:
        """Where a robot connects to reach `policy` through `proxy` (path = the policy spec)."""
        base = f"ws://127.0.0.1:{self.proxy_port(proxy)}"
        if policy is None or len(self.policies) <= 1:
            return base
        return f"{base}/{policy}"

    def direct_url(self, policy: str | None = None) -> str:
        """Where a robot reaches `policy` without any proxy."""
        assert self.upstream is not None
        if policy is None or len(self.policies) <= 1:
            return self.upstream
        return f"{self.upstream}/{policy}"

    # ------------------------------------------------------------------ REST helper
    def request(self, proxy: str, method: str, path: str, body: Any = None, *,
                content_type: str = "application/json", timeout_s: float = 120.0) -> Any:
        """Call a proxy's REST API with the stack's token; returns the decoded JSON answer."""
        data = None
        if body is not None:
            data = body if isinstance(body, bytes) else json.dumps(body).encode()
        # self.api() is always http://127.0.0.1:PORT (a proxy this stack started).
        req = urllib.request.Request(self.api(proxy) + path, data=data, method=method)  # noqa: S310
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", content_type)
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as resp:  # noqa: S310 (loopback http, above)
                return json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")[:2000]
            raise StackError(f"{method} {path} on proxy {proxy!r}: HTTP {exc.code}: {detail}") from None

    # ------------------------------------------------------------------ internals
    def _spawn(self, name: str, args: list[str], ready: re.Pattern[str] | None) -> None:
        log_path = self.log_dir / f"{name}.log"
        popen = subprocess.Popen(
            [sys.executable, "-m", "safecontract", *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            text=True, env=self.env, cwd=self.run_dir,
        )
        proc = _Proc(name, popen, log_path)
        self._procs[name] = proc
        found = threading.Event()

        def pump() -> None:
            # Copy the child's output to its log file, and spot the ready line on the way.
            with log_path.open("w") as log:
                for line in popen.stdout:  # type: ignore[union-attr]
                    log.write(line)
                    log.flush()
                    if proc.port is None:
                        if ready is None and line.startswith(_PROXY_READY_PREFIX):
                            proc.port = int(json.loads(line[len(_PROXY_READY_PREFIX):])["port"])
                            found.set()
                        elif ready is not None and (m := ready.search(line)):
                            proc.port = int(m.group(1))
                            found.set()
                found.set()

        threading.Thread(target=pump, name=f"log-{name}", daemon=True).start()
        deadline = time.monotonic() + self.start_timeout_s
        while proc.port is None:
            if popen.poll() is not None or time.monotonic() > deadline:
                found.wait(1.0)
                tail = log_path.read_text()[-3000:] if log_path.exists() else ""
                why = "exited" if popen.poll() is not None else f"did not start within {self.start_timeout_s:.0f} s"
                raise StackError(f"{name} {why}; log {log_path}:\n{tail}")
            found.wait(0.05)
        self._wait_healthy(name, proc.port, deadline)

    def _wait_healthy(self, name: str, port: int, deadline: float) -> None:
        url = f"http://127.0.0.1:{port}/healthz"
        while True:
            try:
                with urllib.request.urlopen(url, timeout=2) as resp:
                    if resp.status == 200:
                        return
            except (urllib.error.URLError, OSError):
                pass
            if time.monotonic() > deadline:
                raise StackError(f"{name}: {url} not healthy in time")
            time.sleep(0.05)
