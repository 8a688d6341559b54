"""Decoding frames on the event loop without holding it: ``await unpack(data, limits)``.

One event loop serves every robot, so no single frame may occupy it for long. ``wire.decode_steps``
decodes in steps of at most ``wire.STEP_BYTES`` of input (a few ms of work whatever the bytes are);
between steps this yields to the loop, so other robots' requests, ``/healthz`` and the watchdog
timers of other sessions run while a large or hostile frame is decoded. Frames of at most one step
(every action chunk, small observations) decode in one go, with no yield.

Cancellation (e.g. ``asyncio.timeout`` around an upstream answer's decode) takes effect at the next
step: the decode of an upstream answer sits inside the watchdog deadline.
"""

from __future__ import annotations

import asyncio
from typing import Any

from safecontract.wire import msgpack_numpy as wire


async def unpack(data: bytes | bytearray | memoryview, limits: wire.WireLimits) -> Any:
    """``wire.unpackb(data, limits=limits)``, yielding to the event loop between decode steps.

    Raises ``wire.DecodeError`` exactly as ``unpackb`` does.
    """
    if not isinstance(data, str) and len(data) <= wire.STEP_BYTES:
        return wire.unpackb(data, limits=limits)  # one step anyway: no generator
    steps = wire.decode_steps(data, limits=limits)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value
        await asyncio.sleep(0)


async def scan(data: bytes | bytearray | memoryview, limits: wire.WireLimits,
               keys: tuple[str, ...]) -> dict[str, Any] | None:
    """``wire.scan_steps``: validate a robot frame as ``unpackb`` would, without decoding it, yielding
    to the event loop between steps; returns the top-level ``keys`` it has (None: not a map).

    Raises ``wire.DecodeError`` exactly when ``unpackb`` would.
    """
    steps = wire.scan_steps(data, limits=limits, keys=keys)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value
        await asyncio.sleep(0)
