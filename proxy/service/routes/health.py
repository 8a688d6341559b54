"""``/healthz`` (``OK\\n`` to any method, like openpi's server), ``GET /readyz`` and ``GET /metrics``.

``/healthz`` is liveness only, exactly as openpi's ``process_request`` answers it. ``/readyz`` is
readiness: 200 when the upstream policy server answers its own ``/healthz``, else 503 (robots that
arrive now wait for it, or are refused). Neither names the upstream's address.
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from safecontract.proxy.service.metrics import CONTENT_TYPE
from safecontract.proxy.service.routes.deps import Service
from safecontract.proxy.service.upstream import probe_upstream

router = APIRouter(tags=["health"])

_OTHER_METHODS = ["HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS"]
_READY_PROBE_TIMEOUT_S = 2.0


@router.get("/healthz", response_class=PlainTextResponse)
async def healthz() -> PlainTextResponse:
    return PlainTextResponse("OK\n")


# openpi's server answers 200 to every method on /healthz (load balancers send HEAD): so do we.
router.add_api_route("/healthz", healthz, methods=_OTHER_METHODS, include_in_schema=False,
                     response_class=PlainTextResponse)


@router.get("/readyz")
async def readyz(service: Service) -> JSONResponse:
    """200 ``{"ready": true, ...}`` when the upstream answers its ``/healthz`` within 2 s, else 503."""
    problem = await probe_upstream(service.gateway.connector.url_for(None), timeout=_READY_PROBE_TIMEOUT_S)
    body = {"ready": problem is None, "upstream": "up" if problem is None else problem,
            "sessions": len(service.registry.active())}
    return JSONResponse(body, status_code=200 if problem is None else 503)


@router.get("/metrics")
async def metrics(service: Service) -> Response:
    return Response(service.metrics.render(), media_type=CONTENT_TYPE)
