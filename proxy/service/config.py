"""Configuration of the proxy service (one immutable object, built by the CLI or by tests).

``ProxyConfig``'s field defaults are the one home of the service's defaults: ``safecontract
proxy``'s argparse reads them with ``config_default(name)``.
"""

from __future__ import annotations

import ipaddress
import os
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

TOKEN_ENV = "SAFECONTRACT_TOKEN"
DB_ENV = "SAFECONTRACT_DB"
from safecontract.proxy.enforcement.modes import mode_names  # noqa: E402
from safecontract.proxy.monitors.sample_dispersion import MAX_SAMPLES  # noqa: E402
from safecontract.wire.msgpack_numpy import WireLimits  # noqa: E402


def check_samples(value: Any, where: str = "--samples") -> int:
    """``value`` as the number of samples N (an int in 1..MAX_SAMPLES; 1 = off), else ValueError naming ``where``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_SAMPLES:
        raise ValueError(f"{where} must be an integer in 1..{MAX_SAMPLES} (1 = one sample, no dispersion), "
                         f"got {value!r}")
    return value


def default_db_path() -> Path:
    """Where the SQLite store lives when ``--db`` is not given.

    ``$SAFECONTRACT_DB`` if set, else ``$XDG_DATA_HOME/safecontract/safecontract.db`` (XDG default
    ``~/.local/share``). A per-user data directory rather than ``./safecontract.db`` so that
    contracts do not depend on the directory the proxy happened to be started from.
    """
    env = os.environ.get(DB_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base).expanduser() / "safecontract" / "safecontract.db"


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _default_doors() -> tuple[Any, ...]:
    """The openpi door alone (a function: the door modules import this one)."""
    from safecontract.proxy.service.transports.openpi_ws import OpenpiWsConfig

    return (OpenpiWsConfig(),)


@dataclass(frozen=True)
class ProxyConfig:
    """Everything the service needs. Times in seconds."""

    upstream: str  # ws://HOST:PORT[/path] of the policy server (the service's upstream; /readyz probes it)
    # The config sections of the enabled front doors (transports/: one per door of the DOORS table),
    # e.g. (OpenpiWsConfig(), OpenvlaRestConfig(upstream="http://...")). Default: the openpi door.
    doors: tuple[Any, ...] = field(default_factory=_default_doors)
    host: str = "127.0.0.1"
    port: int = 8765
    contract: str | None = None  # a contract name in the store, or a path to a contract JSON file
    mode: str = "clip"
    exec_steps: int | None = None  # K steps of each chunk the robot executes (None = all)
    upstream_timeout: float = 5.0  # watchdog deadline per request
    # The first answer of each upstream connection: openpi servers compile/warm up on their first
    # infer() (tens of seconds for a JAX model), which is normal, not a fault.
    first_upstream_timeout: float = 120.0
    upstream_connect_timeout: float = 5.0
    # A robot that arrives while its policy server is not up yet (openpi's compose files start both at
    # once): the robot's upgrade is accepted and the proxy retries the upstream this long before it
    # answers openpi's error (text frame, close 1011). 0 = refuse such a robot at once with HTTP 503.
    upstream_wait: float = 300.0
    # On an upstream error (openpi: a traceback text frame, close 1011) the robot gets a hold for the
    # request in flight and then, on its next request, the upstream's error text and close 1011, as
    # it would directly. True: keep answering latched holds until a REST reset instead.
    hold_on_upstream_error: bool = False
    # Sample dispersion (samples.py): N answers per observation, N − 1 of them on extra upstream connections;
    # 1 = off. A contract's ``metadata["samples"]`` wins over this default.
    samples: int = 1
    # After the robot's own answer, the extra samples are awaited this long at most (s); later ones are missing.
    samples_wait: float = 0.05
    token: str | None = None  # REST (and, with require_robot_token, WebSocket) token
    require_robot_token: bool = False  # robots must send the token (implied beyond loopback)
    insecure_no_robot_token: bool = False  # beyond loopback, serve robots that send no token
    insecure_no_token: bool = False  # allow mutating REST calls when no token is configured
    db_path: Path | str = ":memory:"
    # Hold length when no chunk has been seen and the metadata names no ``action_horizon``: longer than
    # any chunk an openpi ActionChunkBroker indexes (pi0: 50, ALOHA ACT: 100), so a hold is never
    # shorter than what the robot may index (a longer hold is only sliced).
    hold_horizon: int = 256
    # Robot frame cap (wire limit). openpi's server has none; 256 MiB is above any multi-camera
    # observation in use (4 x 640x480x3 uint8 = 3.7 MB). Over it: openpi's error shape (text, 1011).
    max_frame_bytes: int = 256 * 1024 * 1024
    # An upstream answer is an action chunk plus timing (a (50, 14) float32 chunk is 2.8 kB): a far
    # smaller cap keeps a hostile or broken policy server from making the proxy receive and copy
    # tens of MB inside one robot's deadline (websockets refuses the frame from its header).
    max_upstream_frame_bytes: int = 4 * 1024 * 1024
    # REST bodies (routes/bodies.py): read only after the token check; over the limit -> 413.
    max_calibration_bytes: int = 512 * 1024 * 1024  # POST /v1/contracts/{name}/calibrate
    max_contract_bytes: int = 8 * 1024 * 1024  # PUT /v1/contracts/{name} (a calibrated one: ~200 kB)
    max_select_bytes: int = 64 * 1024 * 1024  # POST /v1/monitors/select
    max_small_body_bytes: int = 64 * 1024  # every other POST/PUT/DELETE (outcome, reset, ...)
    body_idle_timeout: float = 10.0  # no body byte for this long -> 408
    body_timeout: float = 300.0  # a whole body slower than this -> 408
    audit_flush_interval: float = 0.05  # the audit writer commits at least this often when busy
    audit_queue_size: int = 200_000
    # Audit retention (store.py): the oldest rows beyond either bound are deleted; 0 = unbounded.
    audit_max_rows: int = 1_000_000
    audit_max_age_days: float = 30.0
    # Recorded rollouts (store.py ``rollout_chunks``): every chunk's raw actions and the observation values of
    # the contract's state_key, its fitted families' keys and ``rollout_keys``, per session and episode, so that
    # ``POST /v1/contracts/{name}/calibrate-policy/sessions`` can calibrate a policy alarm on the stored sessions.
    record_rollouts: bool = False
    rollout_keys: tuple[str, ...] = ()
    metrics_queue_size: int = 65_536
    sessions_kept: int = 1000  # finished sessions kept in memory for GET /v1/sessions
    log_level: str = "info"

    def __post_init__(self) -> None:
        if not (self.upstream.startswith("ws://") or self.upstream.startswith("wss://")):
            raise ValueError(f"--upstream must be a ws:// or wss:// URL, got {self.upstream!r}")
        from safecontract.proxy.service.transports import check_doors  # the doors import this module

        check_doors(self.doors)
        if self.mode not in mode_names():
            raise ValueError(f"--mode must be one of {', '.join(mode_names())}, got {self.mode!r}")
        if self.exec_steps is not None and self.exec_steps < 1:
            raise ValueError(f"--exec-steps must be >= 1, got {self.exec_steps}")
        if not self.upstream_timeout > 0:
            raise ValueError(f"--upstream-timeout must be > 0 s, got {self.upstream_timeout}")
        if not self.first_upstream_timeout > 0:
            raise ValueError(f"--first-upstream-timeout must be > 0 s, got {self.first_upstream_timeout}")
        if not self.upstream_wait >= 0:
            raise ValueError(f"--upstream-wait must be >= 0 s, got {self.upstream_wait}")
        check_samples(self.samples)
        if not (0 <= self.samples_wait <= self.upstream_timeout):
            raise ValueError(f"--samples-wait must be in 0..--upstream-timeout ({self.upstream_timeout:g}) s, "
                             f"got {self.samples_wait}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {self.port}")
        if self.hold_horizon < 1:
            raise ValueError(f"hold_horizon must be >= 1, got {self.hold_horizon}")
        if self.token is not None and len(self.token) < 8:
            raise ValueError("the token must be at least 8 characters")
        if self.require_robot_token and not self.token:
            raise ValueError(
                f"--require-robot-token needs a token: pass --token T or set {TOKEN_ENV}"
            )
        if self.robot_token_required and not self.token:
            raise ValueError(
                f"listening on {self.host} (beyond loopback): robots must authenticate, so a token is needed "
                f"(--token T or {TOKEN_ENV}; robots send 'Authorization: Api-Key T'), or pass "
                "--insecure-no-robot-token to serve robots that send none"
            )
        for name in ("max_calibration_bytes", "max_contract_bytes", "max_select_bytes", "max_small_body_bytes",
                     "max_frame_bytes", "max_upstream_frame_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 byte, got {getattr(self, name)}")
        if not (self.body_idle_timeout > 0 and self.body_timeout > 0):
            raise ValueError("body timeouts must be > 0 s")
        if self.audit_max_rows < 0 or not self.audit_max_age_days >= 0:
            raise ValueError("audit retention bounds must be >= 0 (0 = unbounded)")
        if self.rollout_keys and not self.record_rollouts:
            raise ValueError("rollout_keys name observation values to record: they need record_rollouts")
        if any(not isinstance(k, str) or not k for k in self.rollout_keys):
            raise ValueError(f"rollout_keys must be non-empty observation keys, got {list(self.rollout_keys)}")

    @property
    def robot_token_required(self) -> bool:
        """Robots must send the token: asked for, or implied by a listen address beyond loopback
        (unless ``insecure_no_robot_token``)."""
        return self.require_robot_token or (not is_loopback(self.host) and not self.insecure_no_robot_token)

    def wire_limits(self, *, upstream: bool = False) -> WireLimits:
        """The decoder limits of robot frames, or of upstream frames: ``max_upstream_frame_bytes`` and
        a tighter structure (an answer is an action array and a few timing maps; a metadata frame a
        small map), which bounds what a hostile answer can cost inside the deadline to a few ms."""
        if upstream:
            return WireLimits(max_frame_bytes=self.max_upstream_frame_bytes, max_container_len=1024,
                              max_containers=4096, max_items=1 << 16)
        # An array element is at least one byte: a frame within the byte cap is never refused for its
        # element count (a 256 MiB uint8 image stack is 2**28 elements).
        return WireLimits(max_frame_bytes=self.max_frame_bytes,
                          max_elements=max(WireLimits.max_elements, self.max_frame_bytes))


def config_default(name: str) -> Any:
    """The default of ``ProxyConfig.<name>`` (KeyError for a field without one, or no such field)."""
    for f in fields(ProxyConfig):
        if f.name == name:
            if f.default is MISSING:
                raise KeyError(f"ProxyConfig.{name} has no default")
            return f.default
    raise KeyError(f"ProxyConfig has no field {name!r}")
