"""Token checks for the REST and WebSocket sides.

Policy (documented in ``safecontract proxy --help``):

- Read-only REST endpoints (GET) are open; the service binds 127.0.0.1 unless told otherwise.
- Every non-GET REST endpoint needs ``Authorization: Bearer <token>`` or ``Authorization: Api-Key
  <token>``. A missing or wrong token is 401 (counted). If the proxy has **no** token configured,
  these endpoints answer 403 with instructions, unless it was started with ``--insecure-no-token``.
- With ``--require-robot-token`` the WebSocket upgrade needs openpi's ``Authorization: Api-Key
  <token>`` header (``Bearer`` is accepted too); otherwise the upgrade is refused with HTTP 401.

Tokens are compared with ``hmac.compare_digest`` on their UTF-8 bytes (constant time in the
length of the presented token; the length of the expected token is not secret-dependent).
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from enum import Enum

from safecontract.proxy.service.config import TOKEN_ENV

_SCHEMES = ("bearer", "api-key")


def parse_authorization(value: str | None) -> str | None:
    """The token of a ``Bearer <t>`` or ``Api-Key <t>`` header value, else None."""
    if not value:
        return None
    scheme, _, token = value.strip().partition(" ")
    if scheme.lower() not in _SCHEMES:
        return None
    token = token.strip()
    return token or None


def tokens_equal(expected: str, presented: str | None) -> bool:
    """Constant-time token comparison."""
    if presented is None:
        return False
    return hmac.compare_digest(expected.encode("utf-8"), presented.encode("utf-8"))


class AuthResult(Enum):
    OK = "ok"
    MISSING = "missing"  # no usable Authorization header -> 401
    INVALID = "invalid"  # wrong token -> 401
    NOT_CONFIGURED = "not_configured"  # no token set on the proxy -> 403


NO_TOKEN_MESSAGE = (
    "this endpoint changes state and the proxy has no API token configured; restart it with "
    f"--token TOKEN (or the environment variable {TOKEN_ENV}=TOKEN) and send "
    "'Authorization: Bearer TOKEN', or pass --insecure-no-token for local development"
)


@dataclass(frozen=True)
class Authenticator:
    """Decides on a request's Authorization header."""

    token: str | None
    insecure_no_token: bool = False

    def check_mutating(self, header: str | None) -> AuthResult:
        """For non-GET REST calls."""
        if self.token is None:
            return AuthResult.OK if self.insecure_no_token else AuthResult.NOT_CONFIGURED
        presented = parse_authorization(header)
        if presented is None:
            return AuthResult.MISSING
        return AuthResult.OK if tokens_equal(self.token, presented) else AuthResult.INVALID

    def check_robot(self, header: str | None) -> AuthResult:
        """For the WebSocket upgrade when ``--require-robot-token`` is set."""
        if self.token is None:  # config validation forbids this; refuse rather than allow
            return AuthResult.NOT_CONFIGURED
        presented = parse_authorization(header)
        if presented is None:
            return AuthResult.MISSING
        return AuthResult.OK if tokens_equal(self.token, presented) else AuthResult.INVALID
