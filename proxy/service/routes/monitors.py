"""``POST /v1/monitors/select``: ``select_monitors(body)`` on labelled episodes; bad bodies are 422.

The body is read after the token check, within ``max_select_bytes`` (``routes/bodies.py``), and
parsed and evaluated off the event loop (``jobs.select_job``).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from safecontract.proxy.selection.schema import BODY_SCHEMA
from safecontract.proxy.service.jobs import JobError, select_job
from safecontract.proxy.service.routes.bodies import as_http, read_body
from safecontract.proxy.service.routes.deps import Service, Write

router = APIRouter(tags=["monitors"])

SELECT_BODY: dict[str, Any] = {
    "required": True,
    "description": ("labelled episodes: executed `actions`, the proxy's chunk records (`chunks` with `executed`, "
                    "`states`, `received_at`) or precomputed `metrics` (architecture.md); at most "
                    "`max_select_bytes`"),
    "content": {"application/json": {"schema": BODY_SCHEMA}},
}


@router.post("/v1/monitors/select", dependencies=[Write], openapi_extra={"requestBody": SELECT_BODY})
async def select(service: Service, request: Request) -> Any:
    cfg = service.config
    async with read_body(request, limit=cfg.max_select_bytes, config=cfg) as body:
        try:
            return await service.jobs.run(select_job, body)
        except JobError as exc:
            raise as_http(exc) from None
