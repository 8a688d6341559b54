"""``ProxyService``: everything one proxy app instance owns, wired together.

One EventBus, SQLite store, audit writer, Prometheus registry, session registry, contract source,
upstream connector, session gateway and front doors (one per section of ``config.doors``) per
instance, so several apps can run in one process (tests). REST routers reach it as
``request.app.state.service`` (``routes/deps.py``).
"""

from __future__ import annotations

from safecontract.proxy.service.audit_writer import AuditWriter
from safecontract.proxy.service.auth import Authenticator
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.contract_source import ContractSource
from safecontract.proxy.service.events import EventBus
from safecontract.proxy.service.gateway import SessionGateway
from safecontract.proxy.service.jobs import JobRunner
from safecontract.proxy.service.metrics import ProxyMetrics
from safecontract.proxy.service.session import SessionRegistry
from safecontract.proxy.service.store import Store
from safecontract.proxy.service.transports import FrontDoor, door_class
from safecontract.proxy.service.upstream import OpenpiUpstreamConnector


class ProxyService:
    """Everything one app instance owns. ``start``/``stop`` run the background threads."""

    def __init__(self, config: ProxyConfig) -> None:
        self.config = config
        self.bus = EventBus()
        self.store = Store(config.db_path)
        self.auth = Authenticator(config.token, config.insecure_no_token)
        self.metrics = ProxyMetrics(self.bus, queue_size=config.metrics_queue_size)
        self.writer = AuditWriter(
            self.store, self.bus, flush_interval=config.audit_flush_interval, queue_size=config.audit_queue_size,
            max_rows=config.audit_max_rows, max_age_s=config.audit_max_age_days * 86400.0,
            rollouts=config.record_rollouts,
        )
        self.registry = SessionRegistry(keep=config.sessions_kept)
        self.metrics.track_active_sessions(lambda: len(self.registry.active()))
        self.contracts = ContractSource(config.contract, self.store, mode=config.mode, exec_steps=config.exec_steps)
        self.gateway = SessionGateway(
            config,
            bus=self.bus,
            metrics=self.metrics,
            registry=self.registry,
            contracts=self.contracts,
            auth=self.auth,
            connector=OpenpiUpstreamConnector(config),
        )
        #: the enabled front doors, in ``config.doors`` order (the app starts them in it, stops them reversed)
        self.doors: tuple[FrontDoor, ...] = tuple(door_class(section)(section, self.gateway)
                                                  for section in config.doors)
        self.jobs = JobRunner()  # body parsing and CPU-heavy REST work, off the event loop (jobs.py)
        self._started = False

    def start(self) -> None:
        if not self._started:
            # Before the first robot: this process owns the sessions it opens; those of a proxy
            # that was killed are closed now (reason "restart"); the retention applies from here.
            self.store.register_instance()
            self.store.close_orphaned_sessions()
            self.store.prune_audit(max_rows=self.config.audit_max_rows,
                                   max_age_s=self.config.audit_max_age_days * 86400.0)
            self.writer.start()
            self.metrics.start()
            self._started = True

    def stop(self) -> None:
        if self._started:
            self.writer.stop()
            self.metrics.stop()
            self._started = False
        self.jobs.close()
        self.store.close()
