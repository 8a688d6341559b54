"""REST work that must not hold up robots: parsing request bodies and the CPU-heavy endpoints.

The robots and the REST API share one event loop and one GIL. ``json.loads`` holds the GIL for its
whole run (about 60 ms per MB of ``[[],[],...]``, whatever thread runs it), and calibration or
monitor selection are seconds of Python and numpy. So every body-taking endpoint is a *job*: a
plain function of the raw body (``JobInput``) that parses, validates and computes, and returns a
small, picklable, JSON-safe result. ``JobRunner.run`` runs it

- in a worker thread of this process when the body is at most ``INLINE_BYTES`` (256 KiB: the
  parse holds the GIL for a few ms at most), or
- in the service's **job process** (one child, spawned at the first large body, reused) when the
  body is larger: the parse and the computation then never touch the proxy's GIL. The body is
  handed over as a temporary file (``routes/bodies.py`` spooled it while it arrived), not pickled.

A job reports bad input by raising ``JobError(status, detail)`` (the route answers that status);
any other exception is a bug and becomes the route's 500. Bodies are bounded: JSON at most
``MAX_JSON_DEPTH`` deep (deeper is 422, never a RecursionError), msgpack with ``wire`` limits.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, TypeVar

from safecontract.wire import msgpack_numpy as wire
from safecontract.wire.json_safe import json_safe

log = logging.getLogger("safecontract.proxy")

INLINE_BYTES = 256 * 1024
MAX_JSON_DEPTH = 64
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")

T = TypeVar("T")


class JobError(Exception):
    """Bad input: the route answers ``status`` with ``{"detail": detail}``. Picklable."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(status, detail)
        self.status = status
        self.detail = detail


@dataclass(frozen=True)
class JobInput:
    """A request body as a job receives it: in memory (``data``) or in a temporary file (``path``)."""

    content_type: str  # lower-case media type without parameters ("" when absent)
    size: int
    data: bytes | None = None
    path: str | None = None

    def read(self) -> bytes:
        if self.data is not None:
            return self.data
        assert self.path is not None
        with open(self.path, "rb") as f:
            return f.read()


# ------------------------------------------------------------------------------ bounded parsing


def parse_json(raw: bytes) -> Any:
    """JSON with bounded depth: 422 for invalid, non-UTF-8 or deeper than ``MAX_JSON_DEPTH``."""
    try:
        value = json.loads(raw)
    except RecursionError:
        raise JobError(422, f"invalid JSON body: nested more than {MAX_JSON_DEPTH} deep") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise JobError(422, f"invalid JSON body: {exc}") from None
    check_depth(value, MAX_JSON_DEPTH)
    return value


def check_depth(root: Any, max_depth: int) -> None:
    """JobError 422 if dicts/lists nest deeper than ``max_depth`` (iterative: no recursion)."""
    stack: list[tuple[Any, int]] = [(root, 1)]
    while stack:
        node, depth = stack.pop()
        if not isinstance(node, (dict, list)):
            continue
        if depth > max_depth:
            raise JobError(422, f"invalid body: nested more than {max_depth} deep")
        stack.extend((child, depth + 1) for child in (node.values() if isinstance(node, dict) else node))


def parse_object(body: JobInput, *, allow_msgpack: bool = False, limits: wire.WireLimits | None = None) -> dict:
    """The body as a JSON object (or a msgpack-numpy map, if allowed); 415/422 otherwise."""
    ctype = body.content_type
    raw = body.read()
    if allow_msgpack and ctype in MSGPACK_TYPES:
        try:
            value = wire.unpackb(raw, limits=limits or wire.DEFAULT_LIMITS)
        except wire.DecodeError as exc:
            raise JobError(422, f"invalid msgpack body: {exc.reason}") from None
    elif ctype in ("application/json", "") or ctype.endswith("+json"):
        value = parse_json(raw)
    else:
        kinds = "application/json or application/msgpack" if allow_msgpack else "application/json"
        raise JobError(415, f"unsupported Content-Type {ctype!r}; use {kinds}")
    if not isinstance(value, dict):
        raise JobError(422, "the body must be an object")
    return value


# ------------------------------------------------------------------------------ the jobs


def contract_job(body: JobInput, name: str, mode: str, exec_steps: int | None) -> dict[str, Any]:
    """``PUT /v1/contracts/{name}``: the contract as it will be stored, validated by the loader the
    guard uses (``contract_source.load_guard``); 422 saying what is wrong otherwise."""
    from safecontract.proxy.service.contract_source import load_guard

    value = parse_object(body)
    try:
        # The URL names the contract: a "name" in the body (e.g. copied from another contract) is replaced.
        contract, _guard = load_guard({**value, "name": name}, mode=mode, exec_steps=exec_steps)
    except (ValueError, TypeError) as exc:
        raise JobError(422, f"invalid contract: {exc}") from None
    assert contract is not None
    return json_safe(contract.to_dict())


def calibrate_job(body: JobInput, name: str, mode: str, exec_steps: int | None) -> dict[str, Any]:
    """``POST /v1/contracts/{name}/calibrate``: parse and validate the body (calibration_body.py),
    calibrate, check the result with the guard's loader; returns {contract, report, table}."""
    from safecontract.proxy.guard import calibrate_contract
    from safecontract.proxy.service.calibration_body import MSGPACK_LIMITS, parse_calibration
    from safecontract.proxy.service.contract_source import load_guard

    episodes, kwargs = parse_calibration(parse_object(body, allow_msgpack=True, limits=MSGPACK_LIMITS))
    try:
        contract, report = calibrate_contract(episodes, name=name, **kwargs)
    except (ValueError, TypeError) as exc:
        raise JobError(422, f"calibration failed: {exc}") from None
    try:
        load_guard(contract, mode=mode, exec_steps=exec_steps)
    except (ValueError, TypeError) as exc:  # a calibration the guard cannot run is not stored
        raise JobError(422, f"the calibrated contract cannot be loaded: {exc}") from None
    return json_safe({"contract": contract.to_dict(), "report": report.to_dict(), "table": report.format_table()},
                     max_array=4096)


def calibrate_policy_job(body: JobInput, name: str, contract: dict[str, Any], mode: str,
                         exec_steps: int | None) -> dict[str, Any]:
    """``POST /v1/contracts/{name}/calibrate-policy``: parse the rollouts (policy_body.py), calibrate the policy
    alarm and fit the families on them, check the result with the guard's loader; returns {contract, alarm}."""
    from safecontract.proxy.service.contract_source import load_guard
    from safecontract.proxy.service.policy_body import calibrated_contract, parse_policy_calibration

    parsed = parse_policy_calibration(parse_object(body), contract.get("state_key"))
    out, alarm = calibrated_contract(contract, parsed)
    out["name"] = name
    try:
        load_guard(out, mode=mode, exec_steps=exec_steps)
    except (ValueError, TypeError) as exc:
        raise JobError(422, f"the calibrated contract cannot be loaded: {exc}") from None
    return json_safe({"contract": out, "alarm": alarm}, max_array=1 << 20)


def select_job(body: JobInput) -> Any:
    """``POST /v1/monitors/select``: ``select_monitors(body)``; its ValueError is a 422."""
    from safecontract.proxy.selection.ranking import select_monitors

    value = parse_object(body)
    try:
        result = select_monitors(value)
    except ValueError as exc:
        raise JobError(422, str(exc)) from None
    except (TypeError, KeyError, IndexError) as exc:
        # select_monitors should raise ValueError for bad bodies; never let bad input become a 500.
        raise JobError(422, f"invalid body: {type(exc).__name__}: {exc}") from None
    return json_safe(result, max_array=4096)


# ------------------------------------------------------------------------------ running them


def _warm() -> int:
    """The child's start: a lower CPU priority (robots first: on a busy machine the scheduler
    prefers the proxy's event loop to a calibration), then the guard core, imported once."""
    with contextlib.suppress(OSError):
        os.nice(10)
    import safecontract.proxy.guard
    import safecontract.proxy.selection.ranking  # noqa: F401

    return os.getpid()


class JobRunner:
    """Runs jobs in a thread (small bodies) or in one reusable child process (large bodies)."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._closed = False

    def _process_pool(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise JobError(503, "the proxy is shutting down")
            if self._pool is None:
                # spawn: a fresh interpreter (forking a process with threads and an event loop is unsafe).
                self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_warm)
            return self._pool

    async def run(self, job: Callable[..., T], body: JobInput, *args: Any) -> T:
        """``job(body, *args)`` off the event loop; raises what the job raises (JobError for bad input)."""
        if body.path is None:
            return await asyncio.to_thread(job, body, *args)
        pool = self._process_pool()
        try:
            return await asyncio.wrap_future(pool.submit(job, body, *args))
        except BrokenProcessPool:
            # The child died (killed, out of memory): the next large body gets a new one.
            with self._lock:
                if self._pool is pool:
                    self._pool = None
            log.error("the job process died while running %s", getattr(job, "__name__", job))
            raise JobError(503, "the proxy's job process failed on this body (see the proxy log); retry") from None

    def close(self) -> None:
        """Stop the child (a job still running is killed: its request gets no answer anyway)."""
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            # Private, but the only way to stop a worker in the middle of a job before Python 3.14.
            processes = list(getattr(pool, "_processes", {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in processes:
                if proc.is_alive():
                    proc.kill()
