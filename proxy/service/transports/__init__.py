"""Robot-facing transports: each frames bytes for one protocol and calls the session seam.

``openpi_ws``: openpi's WebSocket protocol (msgpack-numpy, metadata frame first, text frame + close
1011 on errors), on websockets' asyncio protocol, handed the socket by uvicorn at the upgrade.
``openvla_rest``: OpenVLA's ``deploy.py`` protocol, ``POST /act`` with a json-numpy body (its
upstream: ``upstream_openvla.py``). The session seam a transport calls is
``robot_session.GuardedSession``.

How to add a transport (``openvla_rest`` followed these steps):

1. Write ``transports/<protocol>.py``. It decodes and validates the robot's bytes and encodes the
   answers; nothing else.
2. On a robot's arrival: ``session = await gateway.open(authorization=..., path=..., peer=...,
   surface=...)``. On ``SessionRefused`` answer with ``exc.status`` / ``exc.message`` (no session
   exists). If the protocol greets with metadata, send ``session.hello()``.
3. Per request: a frame that does not decode -> ``session.robot_frame_rejected(message)``, then
   the protocol's error. Otherwise ``answer = await session.answer(observation, payload,
   received_at=clock())`` (``payload``: the robot's bytes, forwarded verbatim to the upstream;
   ``observation``: at least the top-level ``reset`` and ``session.state_key`` values the robot
   sent; the session reads nothing else). ``NoSafeHold`` -> the protocol's error (openpi: one text
   frame, close 1011), never an action. Else encode ``answer.response`` (the upstream's map with
   ``actions`` = the enforced (H, D) chunk, ``safety``, ``proxy_timing``), send it, then call
   ``session.after_send(answer)`` (monitoring and events run after the send, never before it).
4. When the robot leaves: ``await session.close(reason)`` (always, in a ``finally``).
5. An upstream of another protocol: implement ``UpstreamConnector`` / ``UpstreamClient``
   (upstream.py) and hand it to the ``SessionGateway``.
6. Mount the transport in ``app.py`` and test it with that protocol's real client
   (tests/test_service_relay.py does it for openpi-client).

A transport checks robot frames with bounded work that yields to the event loop (``cooperative.scan``:
the decoder's rules without decoding, bin payloads skipped; ``cooperative.unpack`` where it needs the
whole value): one robot's frame must never hold up the others. ``ws_large_frames`` reads and sends
large WebSocket frames in pieces for the same reason.
"""
