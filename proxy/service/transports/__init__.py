"""Robot-facing front doors: each frames bytes for one protocol and calls the session seam.

``DOORS`` is the one table of them (name -> ``FrontDoor`` class, ``door.py``); the app builds one
door per section in ``ProxyConfig.doors`` and runs them all through one lifecycle (``app.py``):

``openpi_ws``: openpi's WebSocket protocol (msgpack-numpy, metadata frame first, text frame + close
1011 on errors), on websockets' asyncio protocol, handed the socket by uvicorn at the upgrade (the
door's ``ws_protocol``). Section ``OpenpiWsConfig``; always enabled by ``safecontract proxy``.
``openvla_rest``: OpenVLA's ``deploy.py`` protocol, ``POST /act`` with a json-numpy body (an ASGI
route; its own upstream connector, ``upstream_openvla.py``). Section ``OpenvlaRestConfig``
(``--openvla-upstream URL``). ``streaming.ChunkStream`` adapts the seam to protocols that are not
one request, one answer (an observation stream plus polled action chunks: LeRobot's async gRPC).

How to add a front door (tests/test_recipes.py follows these steps with a throwaway door):

1. Write ``transports/<protocol>.py``: a frozen dataclass, its config section, and one
   ``FrontDoor`` subclass with ``section = <that dataclass>``, built as ``(section, gateway)``.
   Declare how it is served: ``routes()`` (ASGI routes the app mounts), ``ws_protocol``
   (uvicorn's ``ws=`` hook; one door per app), or a server of its own in ``async start()`` /
   ``async stop()``; ``stop()`` also ends the sessions the door still holds. An upstream of
   another protocol: implement ``UpstreamConnector`` / ``UpstreamClient`` (``upstream.py``) and
   set ``self.connector`` in ``__init__``; left None, the door relays to the service's
   ``--upstream`` (openpi).
2. On a robot's arrival: ``session = await self.open_session(authorization=..., path=...,
   peer=..., surface=...)``. On ``SessionRefused`` answer with ``exc.status`` / ``exc.message``
   (no session exists). If the protocol greets with metadata, send ``session.hello()``.
3. Per request: a frame that does not decode -> ``session.robot_frame_rejected(message)``, then
   the protocol's error. Otherwise ``answer = await session.answer(observation, RobotBody(codec,
   data), received_at=clock())`` (``robot_body.py``: the robot's bytes, forwarded verbatim to the
   upstream, and their codec, which the dashboard decodes by; ``observation``: at least the
   top-level values of ``session.wanted_keys`` the robot sent (``reset``, the contract's ``state_key``
   and the observation keys the monitors read); the session reads nothing
   else). ``NoSafeHold`` -> the protocol's error (openpi: one text frame, close 1011), never an
   action. Else encode ``answer.response`` (the upstream's map with ``actions`` = the enforced
   (H, D) chunk, ``safety``, ``proxy_timing``), send it, then call ``session.after_send(answer)``
   (monitoring and events run after the send, never before it). A streaming protocol calls
   ``ChunkStream.offer`` / ``poll`` / ``after_send`` instead (``streaming.py``).
4. When the robot leaves: ``await session.close(reason)`` (always, in a ``finally``).
5. Add one entry to ``DOORS`` below, and, for the command line, map its flags onto its section in
   ``commands/proxy.py`` (``doors_from_args``). Test it with that protocol's real client
   (tests/test_service_relay.py does it for openpi-client, tests/test_service_openvla.py for
   deploy.py's client).

A door checks robot frames with bounded work that yields to the event loop (``cooperative.scan``:
the decoder's rules without decoding, bin payloads skipped; ``cooperative.unpack`` where it needs the
whole value): one robot's frame must never hold up the others. ``ws_large_frames`` (in the service
package: the upstream side uses it too) reads and sends large WebSocket frames in pieces for the same
reason.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from safecontract.proxy.service.transports.door import FrontDoor
from safecontract.proxy.service.transports.openpi_ws import OpenpiWebsocketDoor
from safecontract.proxy.service.transports.openvla_rest import OpenvlaRestDoor

#: every front door the service can run, by name
DOORS: dict[str, type[FrontDoor]] = {
    "openpi_ws": OpenpiWebsocketDoor,
    "openvla_rest": OpenvlaRestDoor,
}


def door_class(section: Any) -> type[FrontDoor]:
    """The door in ``DOORS`` whose section type ``section`` is. Raises ValueError for none."""
    for cls in DOORS.values():
        if type(section) is cls.section:
            return cls
    raise ValueError(f"no front door in the table takes a {type(section).__name__} section "
                     f"(doors: {', '.join(DOORS)})")


def check_doors(sections: Sequence[Any]) -> None:
    """Raise ValueError unless ``sections`` names at least one door, each at most once."""
    if not sections:
        raise ValueError("no front door enabled: robots could not connect")
    names = [name for section in sections for name, cls in DOORS.items() if cls is door_class(section)]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"front door enabled twice: {', '.join(twice)}")


__all__ = ["DOORS", "FrontDoor", "check_doors", "door_class"]
