"""Contracts: list, get (any version), versions, PUT (new version), DELETE (hide), calibrate.

Every stored change is a new version; the body of ``POST /v1/contracts/{name}/calibrate`` is
described (and validated) in ``calibration_body.py``.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from safecontract.proxy.contract import Contract
from safecontract.proxy.service.routes.calibration_body import OPENAPI_REQUEST_BODY, parse_calibration, read_body
from safecontract.proxy.service.routes.deps import NameParam, Service, Write, check_name
from safecontract.proxy.service.store import to_jsonable

router = APIRouter(tags=["contracts"])


@router.get("/v1/contracts")
async def list_contracts(service: Service) -> dict[str, Any]:
    return {"contracts": await run_in_threadpool(service.store.list_contracts)}


@router.get("/v1/contracts/{name}")
async def get_contract(service: Service, name: NameParam,
                       version: Annotated[int | None, Query(ge=1)] = None) -> dict[str, Any]:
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


@router.put("/v1/contracts/{name}", dependencies=[Write])
async def put_contract(
    service: Service,
    name: NameParam,
    body: Annotated[dict[str, Any], Body(description="a contract (Contract.to_dict()); its name is the URL's")],
) -> dict[str, Any]:
    check_name(name)
    try:
        # The URL names the contract: a "name" in the body (e.g. copied from another contract) is replaced.
        contract = Contract.from_dict({**body, "name": name})
    except (ValueError, TypeError) as exc:
        raise HTTPException(status_code=422, detail=f"invalid contract: {exc}") from None
    stored = contract.to_dict()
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
    body = await read_body(request, service.config.max_calibration_bytes)
    episodes, kwargs = parse_calibration(body)
    # calibrate() plus the monitor thresholds derived from the same demos (stored in the contract).
    from safecontract.proxy.guard import calibrate_contract as calibrate

    try:
        # CPU-bound: off the event loop so robots keep being served.
        contract, report = await run_in_threadpool(lambda: calibrate(episodes, name=name, **kwargs))
    except (ValueError, TypeError) as exc:
        raise HTTPException(status_code=422, detail=f"calibration failed: {exc}") from None
    stored = contract.to_dict()
    version = await run_in_threadpool(service.store.put_contract, name, stored, source="calibrate")
    return to_jsonable({"name": name, "version": version, "contract": stored, "report": report.to_dict(),
                        "table": report.format_table()})
