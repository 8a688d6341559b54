"""Policies hosted in worker processes, so that one policy server uses several cores.

The policy server runs inference in threads (``asyncio.to_thread``), so the policies of all its
connections share one interpreter and, for pure-Python work, one core (the GIL). The scripted PushT
expert plans with ~10^5 pymunk steps per plan: with two robots connected, one core plans for both
and the other idles. ``ProcessPolicyPool(n)`` starts ``n`` worker processes; ``pool.factory(build)``
is a PolicySource factory (``sim_server/routes.py``) whose policies live in the worker with the
fewest policies in use. Each returned ``RemotePolicy`` is ChunkPolicy-compatible (``metadata``,
``reset``, ``infer``) plus ``close`` (the server calls it when the connection ends). It is placed
lazily, at its first ``reset`` or ``infer``: the instance a route builds at start-up for its
metadata (and keeps for its first connection) must not pin a worker it may never use, or two busy
robots could share a worker while the other idles. The metadata comes from one instance built per
``build`` and freed at once. Calls into one worker are serialised (one pipe); calls into different
workers run in parallel.

Exceptions keep their meaning across the pipe: ``PolicyDisconnect`` (with ``abort``),
``PolicyInputError`` and ``ValueError`` are raised again in the server; anything else becomes a
``RuntimeError`` carrying the type and message (the worker prints the traceback to its stderr,
which is the server's log). ``build`` must be picklable (e.g. ``functools.partial(make_policy, spec)``).
A worker exits when its pipe closes, so a killed server leaves no worker behind.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import threading
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from safecontract.sim_server.policies.base import ChunkPolicy, PolicyDisconnect, PolicyInputError

__all__ = ["ProcessPolicyPool", "RemotePolicy"]


def _worker_main(conn: Any) -> None:
    """Worker loop: (op, policy id, argument) in, (status, value) out, until 'stop' or EOF."""
    policies: dict[int, Any] = {}
    while True:
        try:
            op, pid, arg = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if op == "new":
                policy = arg()
                policies[pid] = policy
                out: Any = dict(policy.metadata)
            elif op == "reset":
                policies[pid].reset(arg)
                out = None
            elif op == "infer":
                out = np.asarray(policies[pid].infer(arg))
            elif op == "close":
                policies.pop(pid, None)
                out = None
            elif op == "stop":
                conn.send(("ok", None))
                return
            else:
                raise RuntimeError(f"unknown worker operation {op!r}")
            conn.send(("ok", out))
        except PolicyDisconnect as exc:
            conn.send(("disconnect", (str(exc), bool(exc.abort))))
        except PolicyInputError as exc:
            conn.send(("input", str(exc)))
        except ValueError as exc:
            conn.send(("value", str(exc)))
        except Exception as exc:  # noqa: BLE001 - reported to the server, traceback to the log
            traceback.print_exc()
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class _Worker:
    def __init__(self, ctx: Any, index: int) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child,), name=f"policy-worker-{index}", daemon=True)
        self.process.start()
        child.close()
        self.lock = threading.Lock()
        self.open = 0  # connections whose policy lives here

    def call(self, op: str, pid: int, arg: Any = None) -> Any:
        with self.lock:
            try:
                self.conn.send((op, pid, arg))
                status, value = self.conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                raise RuntimeError(f"policy worker {self.process.name} died ({exc!r}); see the server log") from None
        if status == "ok":
            return value
        if status == "disconnect":
            raise PolicyDisconnect(value[0], abort=value[1])
        if status == "input":
            raise PolicyInputError(value)
        if status == "value":
            raise ValueError(value)
        raise RuntimeError(value)


class RemotePolicy:
    """A ChunkPolicy living in a worker process, placed at its first call (see the module docstring)."""

    def __init__(self, pool: ProcessPolicyPool, build: Callable[[], ChunkPolicy], metadata: dict) -> None:
        self._pool, self._build = pool, build
        self.metadata = metadata
        self._worker: _Worker | None = None
        self._pid = 0
        self._closed = False

    def _bound(self) -> _Worker:
        if self._worker is None:
            if self._closed:
                raise RuntimeError("policy is closed")
            self._worker, self._pid, _ = self._pool._place(self._build)
        return self._worker

    def reset(self, seed: int | None = None) -> None:
        self._bound().call("reset", self._pid, seed)

    def infer(self, obs: dict) -> np.ndarray:
        return self._bound().call("infer", self._pid, obs)

    def close(self) -> None:
        """Free the policy in its worker (idempotent; nothing to free if it was never used)."""
        if self._closed:
            return
        self._closed = True
        worker, self._worker = self._worker, None
        if worker is None:
            return
        self._pool._release(worker)
        try:
            worker.call("close", self._pid)
        except RuntimeError:
            pass  # a dead worker holds nothing any more


class ProcessPolicyPool:
    """``processes`` worker processes hosting per-connection policies (spawned, not forked: the
    server's event loop and threads must not be copied into a child)."""

    def __init__(self, processes: int) -> None:
        if processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes}")
        ctx = mp.get_context("spawn")
        self._workers = [_Worker(ctx, i) for i in range(processes)]
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._metadata: dict[int, tuple[Callable[[], ChunkPolicy], dict]] = {}  # id(build) -> (build, metadata)

    def _release(self, worker: _Worker) -> None:
        with self._lock:
            worker.open = max(0, worker.open - 1)

    def _place(self, build: Callable[[], ChunkPolicy]) -> tuple[_Worker, int, dict]:
        """Build ``build()`` in the worker with the fewest policies in use: (worker, policy id, metadata)."""
        with self._lock:
            worker = min(self._workers, key=lambda w: w.open)
            worker.open += 1
            pid = next(self._ids)
        try:
            metadata = worker.call("new", pid, build)
        except BaseException:
            self._release(worker)
            raise
        return worker, pid, metadata

    def metadata_of(self, build: Callable[[], ChunkPolicy]) -> dict:
        """The metadata of ``build()``'s policies: one instance is built (in a worker) and freed at once."""
        cached = self._metadata.get(id(build))
        if cached is not None:
            return cached[1]
        worker, pid, metadata = self._place(build)
        self._release(worker)
        worker.call("close", pid)
        self._metadata[id(build)] = (build, metadata)  # keeps `build` alive, so its id stays unique
        return metadata

    def new_policy(self, build: Callable[[], ChunkPolicy]) -> RemotePolicy:
        """A policy of ``build()``, built now in the least-busy worker (raises what building raises)."""
        policy = RemotePolicy(self, build, self.metadata_of(build))
        policy._bound()
        return policy

    def factory(self, build: Callable[[], ChunkPolicy]) -> Callable[[], RemotePolicy]:
        """A zero-argument PolicySource factory: a fresh policy per call, placed at its first use."""
        return lambda: RemotePolicy(self, build, self.metadata_of(build))

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop every worker (idempotent)."""
        for w in self._workers:
            if w.process.is_alive():
                try:
                    w.call("stop", 0)
                except RuntimeError:
                    pass
            w.process.join(timeout_s)
            if w.process.is_alive():
                w.process.kill()
                w.process.join(timeout_s)
            w.conn.close()
        self._workers = []

    def __enter__(self) -> ProcessPolicyPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
