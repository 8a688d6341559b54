"""What every REST router shares: the app's ProxyService, the write-token check, name checks."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request

from safecontract.proxy.service.auth import NO_TOKEN_MESSAGE, AuthResult
from safecontract.proxy.service.components import ProxyService

NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
NameParam = Annotated[str, Path(description="contract name")]
SessionIdParam = Annotated[str, Path(description="session id (16 hex characters)", max_length=128)]
# SQLite integers are signed 64-bit: a larger id or version would be an OverflowError (a 500).
MAX_SQL_INT = 2**63 - 1
MAX_VERSION = MAX_SQL_INT


def get_service(request: Request) -> ProxyService:
    """The ProxyService of the app serving this request (set by ``create_app``)."""
    return request.app.state.service


Service = Annotated[ProxyService, Depends(get_service)]


def require_write(request: Request) -> None:
    """POST/PUT/DELETE need the token: 403 when none is configured, 401 when it is wrong.

    Runs before the endpoint reads any of the body (routes/bodies.py); the refusal closes the
    connection, so the proxy neither reads nor drains a body it refused.
    """
    service = get_service(request)
    result = service.auth.check_mutating(request.headers.get("authorization"))
    if result is AuthResult.OK:
        return
    service.metrics.auth_failures.labels(surface="rest", reason=result.value).inc()
    if result is AuthResult.NOT_CONFIGURED:
        raise HTTPException(status_code=403, detail=NO_TOKEN_MESSAGE, headers={"Connection": "close"})
    raise HTTPException(
        status_code=401,
        detail="missing or invalid token: send 'Authorization: Bearer <token>' or 'Authorization: Api-Key <token>'",
        headers={"WWW-Authenticate": 'Bearer realm="safecontract"', "Connection": "close"},
    )


Write = Depends(require_write)


def check_name(name: str) -> str:
    """A valid contract name, else 422."""
    if not NAME_RE.fullmatch(name):
        raise HTTPException(
            status_code=422,
            detail="contract names are 1-128 characters of letters, digits, '.', '_' or '-', "
            "starting with a letter or digit",
        )
    return name
