"""``GET /v1/audit``: committed audit rows, filtered by ``session_id`` / ``kind``, paged by ``after``."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool

from safecontract.proxy.service.routes.deps import MAX_SQL_INT, Service

router = APIRouter(tags=["sessions"])


@router.get("/v1/audit")
async def audit(
    service: Service,
    session_id: Annotated[str | None, Query(max_length=128)] = None,
    kind: Annotated[str | None, Query(max_length=64)] = None,
    after: Annotated[int, Query(ge=0, le=MAX_SQL_INT)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
) -> dict[str, Any]:
    rows = await run_in_threadpool(
        lambda: service.store.audit(session_id=session_id, kind=kind, after=after, limit=limit)
    )
    return {"events": rows, "next_after": rows[-1]["id"] if rows else after}
