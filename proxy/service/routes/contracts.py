"""Contracts: list, get (any version), versions, PUT (new version), DELETE (hide), calibrate, calibrate-policy
(on rollouts in the body, or on the sessions the proxy recorded).

Every stored change is a new version. PUT and calibrate read their body only after the token
check, within their limit (``routes/bodies.py``), and validate with the loader a robot session
uses (``contract_source.load_guard``) before storing: what is stored, a robot can load. The
calibrate body is described (and validated) in ``calibration_body.py``.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from safecontract.proxy.service.calibration_body import OPENAPI_REQUEST_BODY
from safecontract.proxy.service.jobs import (
    JobError,
    JobInput,
    calibrate_job,
    calibrate_policy_job,
    contract_job,
    parse_object,
)
from safecontract.proxy.service.policy_body import OPENAPI_REQUEST_BODY as POLICY_BODY
from safecontract.proxy.service.policy_body import SESSIONS_REQUEST_BODY, parse_sessions_request
from safecontract.proxy.service.routes.bodies import as_http, read_body
from safecontract.proxy.service.routes.deps import MAX_VERSION, NameParam, Service, Write, check_name

router = APIRouter(tags=["contracts"])

CONTRACT_BODY: dict[str, Any] = {
    "required": True,
    "description": "a contract (Contract.to_dict()); its name is the URL's",
    "content": {"application/json": {"schema": {"type": "object"}}},
}


@router.get("/v1/contracts")
async def list_contracts(service: Service) -> dict[str, Any]:
    return {"contracts": await run_in_threadpool(service.store.list_contracts)}


@router.get("/v1/contracts/{name}")
async def get_contract(service: Service, name: NameParam,
                       version: Annotated[int | None, Query(ge=1, le=MAX_VERSION)] = None) -> dict[str, Any]:
    check_name(name)
    record = await run_in_threadpool(service.store.get_contract, name, version)
    if record is None:
        what = f"contract {name!r}" + (f" version {version}" if version is not None else "")
        raise HTTPException(status_code=404, detail=f"{what} not found")
    return record.to_dict()


@router.get("/v1/contracts/{name}/versions")
async def contract_versions(service: Service, name: NameParam) -> dict[str, Any]:
    check_name(name)
    versions = await run_in_threadpool(service.store.contract_versions, name)
    if versions is None:
        raise HTTPException(status_code=404, detail=f"contract {name!r} not found")
    return {"name": name, "versions": versions}


@router.put("/v1/contracts/{name}", dependencies=[Write], openapi_extra={"requestBody": CONTRACT_BODY})
async def put_contract(service: Service, name: NameParam, request: Request) -> dict[str, Any]:
    check_name(name)
    cfg = service.config
    async with read_body(request, limit=cfg.max_contract_bytes, config=cfg) as body:
        try:
            stored = await service.jobs.run(contract_job, body, name, cfg.mode, cfg.exec_steps)
        except JobError as exc:
            raise as_http(exc) from None
    version = await run_in_threadpool(service.store.put_contract, name, stored, source="put")
    return {"name": name, "version": version, "contract": stored}


@router.delete("/v1/contracts/{name}", dependencies=[Write], status_code=204)
async def delete_contract(service: Service, name: NameParam) -> Response:
    check_name(name)
    if not await run_in_threadpool(service.store.delete_contract, name):
        raise HTTPException(status_code=404, detail=f"contract {name!r} not found")
    return Response(status_code=204)


@router.post("/v1/contracts/{name}/calibrate", dependencies=[Write],
             openapi_extra={"requestBody": OPENAPI_REQUEST_BODY})
async def calibrate_contract(service: Service, name: NameParam, request: Request) -> dict[str, Any]:
    check_name(name)
    cfg = service.config
    async with read_body(request, limit=cfg.max_calibration_bytes, config=cfg) as body:
        try:
            # Parse, validate and calibrate (CPU-bound) off the event loop: robots keep being served.
            result = await service.jobs.run(calibrate_job, body, name, cfg.mode, cfg.exec_steps)
        except JobError as exc:
            raise as_http(exc) from None
    version = await run_in_threadpool(service.store.put_contract, name, result["contract"], source="calibrate")
    return {"name": name, "version": version, **result}


async def _calibrated_from_demos(service: Any, name: str) -> Any:
    """The stored contract a policy alarm extends (404 when there is none)."""
    check_name(name)
    record = await run_in_threadpool(service.store.get_contract, name, None)
    if record is None:
        raise HTTPException(status_code=404, detail=f"contract {name!r} not found (calibrate it from demos first)")
    return record


@router.post("/v1/contracts/{name}/calibrate-policy", dependencies=[Write],
             openapi_extra={"requestBody": POLICY_BODY})
async def calibrate_policy(service: Service, name: NameParam, request: Request) -> dict[str, Any]:
    """The alarm calibrated on a policy's own rollouts (proxy/alarm/policy_alarm.py): every monitor's threshold
    from the rollouts' per-episode maxima, the fitted families' params; stored as a new version of the contract."""
    record = await _calibrated_from_demos(service, name)
    cfg = service.config
    async with read_body(request, limit=cfg.max_calibration_bytes, config=cfg) as body:
        try:
            result = await service.jobs.run(calibrate_policy_job, body, name, record.body, cfg.mode,
                                            cfg.exec_steps)
        except JobError as exc:
            raise as_http(exc) from None
    version = await run_in_threadpool(service.store.put_contract, name, result["contract"], source="calibrate-policy")
    return {"name": name, "version": version, **result}


@router.post("/v1/contracts/{name}/calibrate-policy/sessions", dependencies=[Write],
             openapi_extra={"requestBody": SESSIONS_REQUEST_BODY})
async def calibrate_policy_from_sessions(service: Service, name: NameParam, request: Request) -> dict[str, Any]:
    """The policy alarm calibrated on the sessions this proxy recorded (``--record-rollouts``) of one upstream
    policy, the episodes whose robot posted an outcome; stored as a new version of the contract."""
    record = await _calibrated_from_demos(service, name)
    cfg = service.config
    async with read_body(request, limit=cfg.max_small_body_bytes, config=cfg) as body:
        try:
            policy, since, limit, rest = parse_sessions_request(parse_object(body))
        except JobError as exc:
            raise as_http(exc) from None
    episodes, left_out = await run_in_threadpool(service.store.stored_rollouts, policy, since=since, limit=limit)
    if not episodes:
        hint = "" if cfg.record_rollouts else " (this proxy does not record them: start it with --record-rollouts)"
        raise HTTPException(status_code=422, detail=(
            f"no recorded episode of policy {policy!r} with an outcome{hint}; robots post outcomes with "
            f"POST /v1/sessions/{{id}}/outcome (left out: {left_out})"))
    data = json.dumps({**rest, "episodes": episodes}).encode()
    try:
        result = await service.jobs.run(calibrate_policy_job, JobInput("application/json", len(data), data), name,
                                        record.body, cfg.mode, cfg.exec_steps)
    except JobError as exc:
        raise as_http(exc) from None
    version = await run_in_threadpool(service.store.put_contract, name, result["contract"],
                                      source="calibrate-policy-sessions")
    sessions = {"episodes": len(episodes), "successes": sum(e["success"] for e in episodes), "left_out": left_out,
                "sessions": len({e["id"].rsplit("/", 1)[0] for e in episodes})}
    return {"name": name, "version": version, "sessions": sessions, **result}
