"""Sessions: list, detail, ``reset`` (clear a latched fault) and the robot's episode ``outcome``.

The outcome body is read after the token check, within ``max_small_body_bytes`` (routes/bodies.py).
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError, field_validator

from safecontract.proxy.service.jobs import JobError, parse_object
from safecontract.proxy.service.routes.bodies import as_http, read_body
from safecontract.proxy.service.routes.deps import Service, SessionIdParam, Write
from safecontract.proxy.service.store import to_jsonable
from safecontract.proxy.service.upstream import UpstreamError

router = APIRouter(tags=["sessions"])


class Outcome(BaseModel):
    """An episode outcome reported by the robot."""

    model_config = ConfigDict(extra="forbid")
    success: StrictBool
    steps: StrictInt = Field(ge=0, le=2**63 - 1)
    coverage: float | None = Field(default=None, ge=0.0, le=1.0)

    @field_validator("coverage")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("coverage must be finite")
        return v


@router.get("/v1/sessions")
async def list_sessions(
    service: Service, state: Annotated[str | None, Query(pattern="^(active|closed)$")] = None
) -> dict[str, Any]:
    sessions = [s.summary() for s in service.registry.all() if state is None or s.state == state]
    return to_jsonable({"sessions": sessions})


OUTCOME_BODY: dict[str, Any] = {
    "required": True,
    "content": {"application/json": {"schema": Outcome.model_json_schema()}},
}


@router.get("/v1/sessions/{session_id}")
async def get_session(service: Service, session_id: SessionIdParam) -> dict[str, Any]:
    session = service.registry.get(session_id)
    if session is not None:
        # Subscribers (audit writer, metrics, Rerun sink) that fell behind and dropped this session's events.
        return {**session.detail(), "event_drops": service.bus.drops_for_session(session_id)}
    record = await run_in_threadpool(service.store.session_record, session_id)
    if record is None:
        raise HTTPException(status_code=404, detail=f"session {session_id!r} not found")
    return to_jsonable(record)


@router.post("/v1/sessions/{session_id}/reset", dependencies=[Write])
async def reset_session(service: Service, session_id: SessionIdParam) -> dict[str, Any]:
    if service.registry.get(session_id) is None:
        raise HTTPException(status_code=404,
                            detail=f"session {session_id!r} not found (or not connected to this proxy)")
    try:
        result = await service.gateway.reset(session_id)
    except LookupError as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from None
    except UpstreamError as exc:
        raise HTTPException(status_code=503, detail=f"upstream still unavailable, fault stays latched: {exc}") from None
    return to_jsonable({"session_id": session_id, **result})


@router.post("/v1/sessions/{session_id}/outcome", dependencies=[Write], openapi_extra={"requestBody": OUTCOME_BODY})
async def post_outcome(service: Service, session_id: SessionIdParam, request: Request) -> dict[str, Any]:
    cfg = service.config
    async with read_body(request, limit=cfg.max_small_body_bytes, config=cfg) as body:
        try:
            outcome = Outcome.model_validate(parse_object(body))  # a few hundred bytes: on the loop
        except JobError as exc:
            raise as_http(exc) from None
        except ValidationError as exc:
            raise HTTPException(status_code=422, detail=exc.errors(include_url=False, include_context=False)) from None
    session = service.registry.get(session_id)
    episode = session.episode if session is not None else 0
    if session is None and await run_in_threadpool(service.store.session_record, session_id) is None:
        raise HTTPException(status_code=404, detail=f"session {session_id!r} not found")
    record = {"success": outcome.success, "steps": outcome.steps, "coverage": outcome.coverage, "episode": episode}
    if session is not None:
        session.outcome = record
    service.bus.publish("outcome", session_id, record)
    persisted = await run_in_threadpool(service.writer.flush, 5.0)
    answer: dict[str, Any] = {"session_id": session_id, "outcome": record, "persisted": persisted}
    if session is not None:
        # The proxy's own counts (alarms included: monitoring of the last chunk has run by now).
        answer["session"] = to_jsonable(session.summary())
    return answer
