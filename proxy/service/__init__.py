"""The network service around the guard core: FastAPI/uvicorn, REST, store, metrics.

The transport seam: ``gateway.SessionGateway`` opens a robot's ``robot_session.GuardedSession``
(guard, watchdog, holds, latching, events; no I/O framing); ``transports/openpi_ws`` is the openpi
WebSocket adapter; ``upstream`` the policy-server side (``OpenpiUpstreamConnector``). The steps to
add a transport are in ``transports/__init__``.

Other modules: ``config`` (ProxyConfig, the one home of the defaults), ``components``
(ProxyService: what one app owns), ``app`` (create_app), ``routes/`` (one REST router per
resource; ``routes/bodies`` reads bodies after the token check, bounded), ``jobs`` (body parsing
and CPU-heavy REST work off the event loop, large bodies in a child process), ``calibration_body``
(the calibrate body's validation), ``contract_source`` (which contract a session gets, and the one
contract loader), ``cooperative`` (frame decoding that yields to the event loop), ``session``
(per-session state, registry), ``events`` (EventBus and the event payloads), ``store`` (SQLite
contracts + audit log; ``store_upkeep``: instances, orphaned sessions, retention),
``audit_writer`` (AuditWriter), ``metrics`` (Prometheus), ``auth`` (tokens), ``server`` (serve /
ProxyServer / ProxyProcess).

Isolation rules: no single frame or body may hold the event loop for more than a few ms
(bounded, stepped decoding; bodies parsed off the loop; ``gc.freeze()`` after start-up so a full
collection never scans the start-up heap), and no slow work (a reset's reconnect) holds a lock a
robot request needs.

Nothing here is imported by ``safecontract`` or ``safecontract.proxy``: the guard core stays light.
"""
