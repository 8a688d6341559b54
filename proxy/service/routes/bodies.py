"""Reading REST request bodies: only after the token check, bounded, with timeouts, spooled.

- **Auth before body.** Every endpoint with a body depends on ``deps.Write`` and takes the
  ``Request`` instead of a body parameter: FastAPI reads and parses a body *parameter* before it
  runs any dependency, so a 100 MB body without a token would be read (and parsed) before its 401.
  This way a request without a valid token is refused from its headers alone, whatever its size,
  and nothing of its body is read.
- **Limits.** Each endpoint names its limit (``ProxyConfig.max_*_bytes``): a ``Content-Length``
  over it is a 413 before any byte is read; a body that grows past it is a 413 when it does. The
  413 names the limit.
- **Timeouts.** No body byte for ``body_idle_timeout`` seconds, or a whole body slower than
  ``body_timeout``: 408. A request that announces a huge body and never sends it is therefore not
  kept open forever (nor, without a token, at all).
- **Spooling.** Up to ``jobs.INLINE_BYTES`` the body stays in memory; past that it goes to a
  temporary file as it arrives (bounded memory), which the job process reads (jobs.py).

Refusals carry ``Connection: close``: the unread rest of a body must not be taken for the next
request on the same connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tempfile
from collections.abc import AsyncIterator
from typing import Any

from fastapi import HTTPException, Request
from starlette.requests import ClientDisconnect

from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.jobs import INLINE_BYTES, JobError, JobInput

CLOSE = {"Connection": "close"}


def refuse(status: int, detail: str) -> HTTPException:
    """An HTTPException that also closes the connection (its body may be half read)."""
    return HTTPException(status_code=status, detail=detail, headers=CLOSE)


def as_http(exc: JobError) -> HTTPException:
    return HTTPException(status_code=exc.status, detail=exc.detail)


def content_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


@contextlib.asynccontextmanager
async def read_body(request: Request, *, limit: int, config: ProxyConfig) -> AsyncIterator[JobInput]:
    """The request's body as a ``JobInput`` (in memory, or a temporary file deleted on exit).

    Raises 413 (over ``limit`` bytes), 408 (too slow), 400 (the client went away mid-body).
    """
    where = f"{request.method} {request.url.path}"
    declared = request.headers.get("content-length")
    if declared is not None and declared.strip().isdigit() and int(declared) > limit:
        raise refuse(413, f"body of {int(declared)} bytes is over the limit of {limit} bytes for {where}")
    loop = asyncio.get_running_loop()
    deadline = loop.time() + config.body_timeout
    chunks: list[bytes] = []
    size = 0
    spool: Any = None
    stream = request.stream().__aiter__()
    try:
        while True:
            remaining = deadline - loop.time()
            try:
                async with asyncio.timeout(min(config.body_idle_timeout, max(remaining, 0.0))):
                    chunk = await anext(stream)
            except StopAsyncIteration:
                break
            except TimeoutError:
                slow = "sent nothing for" if remaining > config.body_idle_timeout else "took longer than"
                limit_s = config.body_idle_timeout if remaining > config.body_idle_timeout else config.body_timeout
                raise refuse(408, f"request body too slow: the client {slow} {limit_s:g} s") from None
            except ClientDisconnect:
                raise refuse(400, "the client disconnected before sending the whole body") from None
            size += len(chunk)
            if size > limit:
                raise refuse(413, f"body is over the limit of {limit} bytes for {where}")
            if spool is None and size > INLINE_BYTES:
                spool = tempfile.NamedTemporaryFile(prefix="safecontract-body-", delete=False)  # noqa: SIM115
                spool.write(b"".join(chunks))
                chunks.clear()
            if spool is not None:
                spool.write(chunk)
            elif chunk:
                chunks.append(chunk)
        if spool is not None:
            spool.close()
            yield JobInput(content_type(request), size, path=spool.name)
        else:
            yield JobInput(content_type(request), size, data=b"".join(chunks))
    finally:
        if spool is not None:
            spool.close()
            with contextlib.suppress(OSError):
                os.unlink(spool.name)
