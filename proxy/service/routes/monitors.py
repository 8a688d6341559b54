"""``POST /v1/monitors/select``: ``select_monitors(body)`` on labelled episodes; bad bodies are 422."""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException
from fastapi.concurrency import run_in_threadpool

from safecontract.proxy.service.routes.deps import Write
from safecontract.proxy.service.store import to_jsonable

log = logging.getLogger("safecontract.proxy")
router = APIRouter(tags=["monitors"])


@router.post("/v1/monitors/select", dependencies=[Write])
async def select(body: Annotated[dict[str, Any], Body(description="labelled episodes (architecture.md)")]) -> Any:
    from safecontract.proxy.select import select_monitors

    try:
        result = await run_in_threadpool(select_monitors, body)
    except ValueError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    except (TypeError, KeyError, IndexError) as exc:
        # select_monitors should raise ValueError for bad bodies; never let bad input become a 500.
        log.warning("select_monitors raised %s on a request body", type(exc).__name__, exc_info=True)
        raise HTTPException(status_code=422, detail=f"invalid body: {type(exc).__name__}: {exc}") from None
    return to_jsonable(result)
