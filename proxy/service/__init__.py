"""The network service around the guard core: FastAPI/uvicorn, REST, store, metrics.

The transport seam: ``gateway.SessionGateway`` opens a robot's ``robot_session.GuardedSession``
(guard, watchdog, holds, latching, events; no I/O framing); ``transports/openpi_ws`` is the openpi
WebSocket adapter; ``upstream`` the policy-server side (``OpenpiUpstreamConnector``). The steps to
add a transport are at the top of ``robot_session``.

Other modules: ``config`` (ProxyConfig, the one home of the defaults), ``components``
(ProxyService: what one app owns), ``app`` (create_app), ``routes/`` (one REST router per
resource), ``contract_source`` (which contract a session gets), ``session`` (per-session state,
registry), ``events`` (EventBus and the event payloads), ``store`` (SQLite contracts + audit log,
AuditWriter), ``metrics`` (Prometheus), ``auth`` (tokens), ``server`` (serve / ProxyServer /
ProxyProcess).

Nothing here is imported by ``safecontract`` or ``safecontract.proxy``: the guard core stays light.
"""
