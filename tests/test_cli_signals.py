"""SIGTERM to a command that starts processes (an experiment's policy server and proxies) stops them.

A job scheduler, ``kill`` or a container stop sends SIGTERM. Python's default is to die at once,
which left the experiment's policy server (and its workers) running with nobody to stop them.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil


def _descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _cmd(p: psutil.Process) -> str:
    try:
        return " ".join(p.cmdline())
    except (psutil.NoSuchProcess, psutil.ZombieProcess, psutil.AccessDenied):
        return ""


def test_sigterm_to_an_experiment_stops_its_stack(tmp_path: Path) -> None:
    # Two workers: the episodes run in a process pool (its queued episodes must not run on after SIGTERM).
    cmd = [sys.executable, "-m", "safecontract", "experiment", "--task", "pusht", "--policy", "pusht-expert",
           "--episodes", "200", "--demos", "4", "--no-nominal", "--conditions", "none", "--max-steps", "300",
           "--workers", "2", "--out", str(tmp_path / "exp"), "--no-progress", "--no-rerun"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    seen: dict[int, psutil.Process] = {}
    try:
        # Wait until the episodes run: a policy server, a proxy and the episode workers are children then.
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            for p in _descendants(proc.pid):
                seen.setdefault(p.pid, p)
            names = [_cmd(p) for p in seen.values()]
            workers = [c for c in psutil.Process(proc.pid).children() if "multiprocessing.spawn" in _cmd(c)]
            if any("policy-server" in n for n in names) and any(" proxy " in f" {n} " for n in names) and workers:
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert any("policy-server" in _cmd(p) for p in seen.values()), "no policy server started"
        time.sleep(1.0)
        for p in _descendants(proc.pid):
            seen.setdefault(p.pid, p)
        proc.send_signal(signal.SIGTERM)
        t_signal = time.monotonic()
        out, _ = proc.communicate(timeout=90)
        # not after the ~200 queued episodes (~1 s each, two at a time): the stack's stop and the workers' end only
        assert time.monotonic() - t_signal < 45, out[-3000:]
        assert proc.returncode == 128 + signal.SIGTERM, out[-3000:]
        assert "terminated" in out
        _, alive = psutil.wait_procs(list(seen.values()), timeout=30)
        assert not alive, [_cmd(p) for p in alive]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for p in seen.values():
            if p.is_running():
                p.kill()
