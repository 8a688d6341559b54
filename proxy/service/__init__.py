"""The network service around the guard core: FastAPI/uvicorn relay, REST, store, metrics.

Modules: ``config`` (ProxyConfig), ``app`` (create_app: REST + WebSocket route), ``relay`` (the
openpi relay and watchdog), ``session`` (per-connection state), ``events`` (EventBus and the event
payloads), ``store`` (SQLite contracts + audit log, AuditWriter), ``metrics`` (Prometheus),
``auth`` (tokens), ``server`` (serve / ProxyServer / ProxyProcess).

Nothing here is imported by ``safecontract`` or ``safecontract.proxy``: the guard core stays light.
"""
