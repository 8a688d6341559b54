"""The REST API, one router per resource. JSON; OpenAPI at ``/docs``.

GET endpoints are open; every POST/PUT/DELETE needs the token (``deps.require_write``, see
``auth.py``). Bad input is always a 4xx with ``{"detail": ...}``, never a 500.

=========================================  =====================================================
``GET /healthz``                           ``OK\\n`` (like openpi)                  health.py
``GET /metrics``                           Prometheus text                          health.py
``GET /v1/contracts``                      ``{"contracts": [{name, version, updated_at, source,
                                           n_versions}]}``                          contracts.py
``GET /v1/contracts/{name}[?version=N]``   ``{name, version, created_at, source, contract}``
``GET /v1/contracts/{name}/versions``      ``{name, versions: [{version, created_at, source}]}``
``PUT /v1/contracts/{name}``               body: a contract; stores a new version
``DELETE /v1/contracts/{name}``            hides it (history kept for the audit trail); 204
``POST /v1/contracts/{name}/calibrate``    JSON or msgpack-numpy body (calibration_body.py);
                                           answers ``{name, version, contract, report, table}``
``POST /v1/contracts/{name}/calibrate-policy``  a policy's rollouts as chunk records (policy_body.py): the
                                           alarm on its own rollouts; ``{name, version, contract, alarm}``
``POST /v1/contracts/{name}/calibrate-policy/sessions``  the same on the sessions the proxy recorded
                                           (``--record-rollouts``) of ``policy``; ``{..., sessions}``
``POST /v1/monitors/select``               ``select_monitors(body)``; its ValueError -> 422  monitors.py
``GET /v1/sessions[?state=active]``        ``{"sessions": [summary]}``              sessions.py
``GET /v1/sessions/{id}``                  counts, latest report, fault state, outcome (or the
                                           persisted record of a session from before a restart)
``POST /v1/sessions/{id}/reset``           clear a latched fault (reconnects upstream), new episode
``POST /v1/sessions/{id}/outcome``         ``{"success": bool, "steps": int, "coverage": float|null}``;
                                           answers after the audit log committed it (``persisted``)
``GET /v1/audit``                          committed audit rows (``session_id``, ``kind``, ``after``,
                                           ``limit``)                               audit.py
=========================================  =====================================================

To add a resource: a module here with ``router = APIRouter(...)`` using ``deps.Service`` and
``deps.Write``, listed in ``ROUTERS``; a test in tests/test_service_rest.py.
"""

from __future__ import annotations

from fastapi import APIRouter

from safecontract.proxy.service.routes import audit, contracts, health, monitors, sessions

ROUTERS: tuple[APIRouter, ...] = (health.router, contracts.router, monitors.router, sessions.router, audit.router)
