"""An OpenVLA-style upstream: ``POST {base}/act`` with a json-numpy body, as OpenVLA's ``deploy.py``.

``OpenvlaUpstream.exchange`` forwards the robot's JSON body verbatim and returns the answer's bytes;
``parse`` turns the answer (one action, a json-numpy array of shape (D,) or (H, D)) into the session
core's shape ``{"actions": (H, D)}`` (a (D,) action is a chunk of one step, ``openvla_1d`` marks it).
deploy.py answers ``"error"`` (HTTP 200) when its model raised: that is an ``upstream_error``.
HTTP has no connection to hold open: ``connect`` builds a pooled client and has no metadata.
"""

from __future__ import annotations

import asyncio
from typing import Any

import httpx

from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.upstream import UpstreamClosed, UpstreamError, UpstreamFault
from safecontract.wire import json_numpy
from safecontract.wire.limits import DecodeError

_ERROR_ANSWER = b'"error"'  # what deploy.py's predict_action returns when it failed


class OpenvlaUpstream:
    """One robot session's view of the OpenVLA-style server (requests one at a time)."""

    def __init__(self, client: httpx.AsyncClient, url: str, *, max_bytes: int,
                 headers: dict[str, str] | None = None) -> None:
        self._client = client
        self._headers = {"content-type": "application/json", **(headers or {})}
        self.url = url
        self.metadata: dict[str, Any] = {}
        self._max_bytes = max_bytes
        self._open = True

    @property
    def is_open(self) -> bool:
        return self._open

    async def exchange(self, payload: bytes) -> bytes | str:
        try:
            r = await self._client.post(self.url, content=payload, headers=self._headers)
        except httpx.HTTPError as exc:
            raise UpstreamClosed(f"upstream request failed ({type(exc).__name__})") from exc
        if r.status_code != 200:
            raise UpstreamFault("upstream_error", f"upstream answered HTTP {r.status_code}", detail=r.text[:2000])
        if len(r.content) > self._max_bytes:
            raise UpstreamFault("invalid_response", f"upstream answer is larger than the {self._max_bytes}-byte limit")
        return r.content

    async def parse(self, answer: bytes | str) -> Any:
        body = answer.encode() if isinstance(answer, str) else answer
        if body.strip() == _ERROR_ANSWER:
            raise UpstreamFault("upstream_error", "upstream answered with an error", detail="error")
        try:
            action = json_numpy.loads_action(body, max_bytes=self._max_bytes)  # a few kB: no yield needed
        except DecodeError as exc:
            raise UpstreamFault("invalid_response", f"upstream response is invalid: {exc.reason}") from exc
        if action.ndim == 1:
            return {"actions": action.reshape(1, -1), "openvla_1d": True}
        return {"actions": action}

    def drop(self) -> None:
        self._open = False  # the pooled client belongs to the connector


class OpenvlaUpstreamConnector:
    """``UpstreamConnector`` for the server at ``base`` (http(s)://HOST:PORT; one pooled HTTP client for
    all sessions). ``config``: the service's timeouts and upstream frame limit."""

    def __init__(self, config: ProxyConfig, base: str) -> None:
        self.config = config
        self._base = base.rstrip("/")
        self._client: httpx.AsyncClient | None = None

    def url_for(self, path: str | None) -> str:
        return self._base + "/act"

    async def connect(self, *, headers: dict[str, str] | None, path: str | None) -> OpenvlaUpstream:
        """A session's upstream; checks that the server accepts TCP connections (else UpstreamError)."""
        if self._client is None:
            self._client = httpx.AsyncClient(timeout=httpx.Timeout(None, connect=self.config.upstream_connect_timeout),
                                             trust_env=False)
        host, port = httpx.URL(self._base).host, httpx.URL(self._base).port
        port = port or (443 if self._base.startswith("https") else 80)
        try:
            async with asyncio.timeout(self.config.upstream_connect_timeout):
                _, writer = await asyncio.open_connection(host, port)
            writer.close()
        except (OSError, TimeoutError) as exc:
            raise UpstreamError(f"cannot connect to upstream {self._base}: {type(exc).__name__}") from exc
        return OpenvlaUpstream(self._client, self.url_for(path), max_bytes=self.config.max_upstream_frame_bytes,
                               headers=headers)

    async def aclose(self) -> None:
        if self._client is not None:
            await self._client.aclose()
            self._client = None
