"""``FrontDoor``: what every robot-facing transport is to the service, and how the service runs it.

A door is one class, built once per app from its config section (a frozen dataclass, the class's
``section``; ``ProxyConfig.doors`` holds the sections of the enabled doors) and the app's one
``SessionGateway``. It declares how it is served, any combination of:

- ``routes()``: ASGI routes the app mounts (an HTTP protocol such as OpenVLA's ``POST /act``);
- ``ws_protocol``: uvicorn's ``ws=`` hook, the protocol class every WebSocket upgrade on the app's
  port is handed to (at most one door of an app may set it);
- ``start()`` / ``stop()``: a server of its own (its own port, e.g. gRPC), started after the service
  and stopped before it, in the app's lifespan. ``stop()`` is also where a door refuses new robots
  and ends the sessions it still holds.

and which upstream it talks to: ``connector`` is an ``UpstreamConnector`` of its own (an OpenVLA
server over HTTP), or None for the service's (``--upstream``, the openpi policy server). The door
opens sessions with ``open_session``, which passes it on.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence
from typing import Any, ClassVar

from starlette.routing import BaseRoute

from safecontract.proxy.service.gateway import SessionGateway
from safecontract.proxy.service.robot_session import GuardedSession
from safecontract.proxy.service.upstream import UpstreamConnector


class FrontDoor:
    """Base class of a front door; a subclass sets ``section`` and overrides what it serves."""

    #: the frozen dataclass of this door's config section (one instance per enabled door in ProxyConfig.doors)
    section: ClassVar[type]
    #: uvicorn's ``ws=`` protocol factory (``(config=, server_state=, app_state=) -> asyncio.Protocol``), or None
    ws_protocol: Callable[..., Any] | None = None

    def __init__(self, section: Any, gateway: SessionGateway) -> None:
        self.config = section
        self.gateway = gateway
        #: this door's own upstream connector, or None: the service's (``gateway.connector``)
        self.connector: UpstreamConnector | None = None

    def routes(self) -> Sequence[BaseRoute]:
        """ASGI routes to mount on the app (none by default)."""
        return ()

    async def start(self) -> None:
        """Start what the door serves on its own (after the service started; nothing by default)."""

    async def stop(self) -> None:
        """Refuse new robots and end this door's sessions; closes its own connector (shutdown)."""
        if self.connector is not None:
            await self.connector.aclose()

    def open_session(self, *, authorization: str | None, path: str, peer: str, surface: str,
                     accept: Callable[[], Awaitable[None]] | None = None) -> Awaitable[GuardedSession]:
        """``SessionGateway.open`` through this door's upstream. Raises SessionRefused."""
        return self.gateway.open(authorization=authorization, path=path, peer=peer, surface=surface,
                                 accept=accept, connector=self.connector)


__all__ = ["FrontDoor"]
