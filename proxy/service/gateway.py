"""Opening robot sessions: robot token, contract, upstream connection, guard, ``session_start``.

``SessionGateway`` is the half of the transport seam (see transports/__init__.py for the steps to add a
front door) that exists before a session does; one per app, shared by every door. Per arriving
robot, ``open``:

1. checks the robot token when ``config.robot_token_required`` (``--require-robot-token``, or a
   listen address beyond loopback without ``--insecure-no-robot-token``): ``SessionRefused`` 401;
2. resolves the contract (latest stored version of ``--contract NAME``, or the file) and builds the
   ``SafetyGuard`` with ``contract_source.load_guard``, off the event loop; 503 if the contract is
   missing or cannot be loaded (never a 500);
3. opens **one** upstream connection (through the door's connector, else the service's) and reads
   its metadata. Unreachable: with
   ``config.upstream_wait`` > 0 and an ``accept`` callback (the transport accepts the robot's
   upgrade, as openpi's newest client waits for a server that is still loading), it retries every
   0.5 s for up to ``upstream_wait`` s; when that ends, or without a wait, ``SessionRefused`` 503
   (``accepted`` tells the transport whether it must answer in-protocol). A robot never starts
   moving on proxy-invented actions;
4. registers the session, publishes ``session_start`` and returns the ``GuardedSession``, whose
   ``hello()`` is the upstream's metadata plus ``"safety": {session_id, contract,
   contract_version, mode, proxy_version, exec_steps, upstream_timeout_s, first_upstream_timeout_s,
   monitor_only, samples[, warning]}``; with ``samples`` N > 1 (the contract's ``metadata["samples"]``, else
   ``--samples``) the session gets an ``ExtraSamples`` (samples.py) whose N − 1 connections open lazily.

Without a robot token a robot's ``Authorization`` header is passed on to the upstream (hosted
policy endpoints use it); with one, the header is the proxy's token and is not passed on.

What a refused robot reads names no internal address (no upstream URL, no path on disk): the
details go to the proxy's log.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from typing import Any

from safecontract._version import __version__
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.service.auth import Authenticator, AuthResult
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.contract_source import ContractSource, load_guard
from safecontract.proxy.service.events import EventBus
from safecontract.proxy.service.metrics import ProxyMetrics
from safecontract.proxy.service.robot_session import GuardedSession
from safecontract.proxy.service.samples import ExtraSamples
from safecontract.proxy.service.session import Session, SessionRegistry, new_session_id
from safecontract.proxy.service.upstream import UpstreamClient, UpstreamConnector, UpstreamError

log = logging.getLogger("safecontract.proxy")

_UPSTREAM_RETRY_S = 0.5  # between connection attempts while a robot waits for its upstream

MONITOR_ONLY_WARNING = (
    "NO CONTRACT CONFIGURED: monitor-only mode. Actions are NOT bounded or rate-limited; only "
    "NaN/Inf/wrongly shaped chunks and upstream faults are replaced by holds. Start the proxy with "
    "--contract NAME_OR_FILE to enforce a contract."
)


class SessionRefused(Exception):
    """A robot may not start a session. The transport refuses it with ``status`` and ``message``."""

    def __init__(self, status: int, message: str, reason: str, *, accepted: bool = False) -> None:
        super().__init__(message)
        self.status = status  # HTTP status (401 auth, 503 contract or upstream unavailable)
        self.message = message
        self.reason = reason  # metrics label of safecontract_rejected_connections_total
        self.accepted = accepted  # the transport's accept callback ran: refuse in-protocol, not with HTTP


class SessionGateway:
    """Opens and tracks the live ``GuardedSession``s of one app, for every front door.

    connector: the service's upstream (``--upstream``, openpi's protocol; ``/readyz`` probes it), used by
    the doors that bring none of their own (``FrontDoor.connector``).
    """

    def __init__(
        self,
        config: ProxyConfig,
        *,
        bus: EventBus,
        metrics: ProxyMetrics,
        registry: SessionRegistry,
        contracts: ContractSource,
        auth: Authenticator,
        connector: UpstreamConnector,
    ) -> None:
        self.config = config
        self.bus = bus
        self.metrics = metrics
        self.registry = registry
        self.contracts = contracts
        self.auth = auth
        self.connector = connector
        self._live: dict[str, GuardedSession] = {}

    def _refuse(self, status: int, message: str, reason: str, *, accepted: bool = False) -> SessionRefused:
        self.metrics.rejected_connections.labels(reason=reason).inc()
        return SessionRefused(status, message, reason, accepted=accepted)

    async def open(self, *, authorization: str | None, path: str, peer: str, surface: str = "ws",
                   accept: Callable[[], Awaitable[None]] | None = None,
                   connector: UpstreamConnector | None = None) -> GuardedSession:
        """A new session for a robot on ``path`` (``peer``: "host:port"). Raises SessionRefused.

        surface: the auth-failure metrics label of the transport (``ws`` for openpi). accept: called
        once, before waiting for an upstream that is not up yet (None: never wait). connector: the
        door's own upstream (None: the service's, ``self.connector``); the session keeps it for resets.
        """
        cfg = self.config
        connector = self.connector if connector is None else connector
        header = authorization
        if cfg.robot_token_required:
            result = self.auth.check_robot(header)
            if result is not AuthResult.OK:
                self.metrics.auth_failures.labels(surface=surface, reason=result.value).inc()
                raise self._refuse(401, "unauthorized: send 'Authorization: Api-Key <token>'", "auth")
            header = None  # our token is not the upstream's business
        try:
            # A SQLite read, a contract parse (calibrated contracts carry ~100 kB of scores) and the
            # guard's construction: off the loop.
            contract, contract_name, contract_version, guard = await asyncio.to_thread(self._load_contract)
        except LookupError as exc:
            log.error("refusing robot connection: %s", exc)
            raise self._refuse(503, f"proxy contract unavailable: {exc}", "contract") from None
        except Exception as exc:  # whatever a stored contract does, the robot gets a 503
            log.error("refusing robot connection: the contract cannot be loaded: %s", exc,
                      exc_info=not isinstance(exc, (ValueError, TypeError)))
            raise self._refuse(503, "proxy contract unusable: the configured contract cannot be loaded "
                                    "(see the proxy log); fix it with PUT or calibrate", "contract") from None
        mode = cfg.mode if contract is not None else "monitor"
        samples = guard.samples   # load_guard: the contract's metadata.samples, else --samples
        headers = {"Authorization": header} if header else None
        upstream = await self._connect_upstream(connector, headers, path, peer, accept)

        state = Session(
            id=new_session_id(), peer=peer, path=path, upstream_url=upstream.url, mode=mode,
            exec_steps=cfg.exec_steps, contract_name=contract_name, contract_version=contract_version,
            guard=guard, upstream=upstream, upstream_metadata=upstream.metadata,
        )
        safety_meta: dict[str, Any] = {
            "session_id": state.id,
            "contract": contract_name,
            "contract_version": contract_version,
            "mode": mode,
            "proxy_version": __version__,
            "exec_steps": cfg.exec_steps,
            "upstream_timeout_s": cfg.upstream_timeout,
            "first_upstream_timeout_s": cfg.first_upstream_timeout,
            "monitor_only": contract is None,
            "samples": samples,
        }
        if contract is None:
            safety_meta["warning"] = MONITOR_ONLY_WARNING
            log.warning("session %s: %s", state.id, MONITOR_ONLY_WARNING)
        session = GuardedSession(
            state, hello={**upstream.metadata, "safety": safety_meta}, config=cfg, bus=self.bus,
            metrics=self.metrics, connector=connector, on_close=self._closed,
            extra_samples=None if samples == 1 else ExtraSamples(samples, connector, path=path, headers=headers,
                                                                 config=cfg),
        )
        self.registry.add(state)
        self._live[state.id] = session
        self.bus.publish("session_start", state.id, {
            "contract": contract_name,
            "contract_version": contract_version,
            "mode": mode,
            "exec_steps": cfg.exec_steps,
            "upstream": state.upstream_url,
            "peer": peer,
            "path": path,
            "monitor_only": contract is None,
            "samples": samples,
            "upstream_metadata": upstream.metadata,
            # For the dashboard's bound series (dashboard/sink.py reads this key).
            "contract_bounds": None if contract is None else {
                "lower": contract.lower.tolist(),
                "upper": contract.upper.tolist(),
                "joint_names": list(contract.joint_names) if contract.joint_names else None,
            },
        })
        return session

    async def _connect_upstream(self, connector: UpstreamConnector, headers: dict[str, str] | None, path: str,
                                peer: str, accept: Callable[[], Awaitable[None]] | None) -> UpstreamClient:
        """One upstream connection, waiting up to ``config.upstream_wait`` s for it. Raises SessionRefused."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.config.upstream_wait
        accepted = False
        while True:
            try:
                upstream = await connector.connect(headers=headers, path=path)
            except UpstreamError as exc:
                remaining = deadline - loop.time()
                if accept is None or remaining <= 0:
                    log.error("refusing robot connection: %s", exc)
                    raise self._refuse(503, "upstream policy server unavailable (see the proxy log)", "upstream",
                                       accepted=accepted) from None
                if not accepted:
                    log.warning("robot %s arrived before its upstream (%s): waiting up to %g s for it", peer, exc,
                                self.config.upstream_wait)
                    await accept()
                    accepted = True
                await asyncio.sleep(min(_UPSTREAM_RETRY_S, remaining))
                continue
            if accepted:
                log.info("robot %s: the upstream is up, serving it", peer)
            return upstream

    def _load_contract(self) -> tuple[Contract | None, str | None, int | None, SafetyGuard]:
        contract, name, version = self.contracts.resolve()
        contract, guard = load_guard(contract, mode=self.config.mode, exec_steps=self.config.exec_steps,
                                     samples=self.config.samples)
        return contract, name, version, guard

    def _closed(self, session: GuardedSession, reason: str) -> None:
        self._live.pop(session.id, None)
        self.registry.close(session.state, reason)

    def live(self, session_id: str) -> GuardedSession | None:
        """The session with this id while its robot is connected, else None."""
        return self._live.get(session_id)

    async def reset(self, session_id: str) -> dict[str, Any]:
        """``GuardedSession.reset`` of a live session. Raises LookupError (ended) / UpstreamError."""
        session = self._live.get(session_id)
        if session is None:
            raise LookupError("the session has ended; the robot must reconnect")
        return await session.reset()

    async def aclose(self) -> None:
        """Wait (briefly) for the service connector's background closes (a door closes its own)."""
        await self.connector.aclose()
