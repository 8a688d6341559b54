"""Monitor families: one class per family, one interface, one registry.

A *family* is a class that computes one or more oriented metrics (higher = more failure-like) of an
episode from what the proxy sees for each chunk (a :class:`ChunkView`). It registers where it is
defined (``@register``), and the guard, the offline metrics and monitor selection pick it up by name:

    @register
    class ChunkSpread(MonitorFamily):
        name = "chunk_spread"
        metrics = ("chunk_spread",)

        def reset(self) -> None:
            self._worst = 0.0

        def update(self, view: ChunkView) -> None:
            self._worst = max(self._worst, float(np.ptp(view.raw, axis=0).max()))

        def values(self) -> dict[str, float]:
            return {"chunk_spread": self._worst}

The same class is the streaming monitor (the guard feeds it chunk by chunk) and the offline metric
(:func:`offline_metrics` feeds it an episode's recorded chunks), so the two cannot disagree.
A family that has a compiled kernel checks ``jit.computes("monitor", name)`` itself; one that has
none always runs its numpy reference, also while other kernels are loaded.

Adding a monitor (one module plus its test):
  1. a ``MonitorFamily`` subclass with ``@register``: ``name``, ``metrics`` (oriented higher = more
     failure-like), ``needs`` (which records beyond the executed stream it reads, from ``RECORDS``),
     ``reset`` / ``update`` / ``values``; thresholds it needs come from ``MonitorConfig`` (config.py);
  2. a test that streams it through ``SafetyGuard.step`` and compares ``offline_metrics``.
A module in this folder registers on first use of the registry (every module here is imported then,
except the ``*_numba`` kernel modules, which import numba); a plugin elsewhere registers when imported.
The guard's report, the REST reports, monitor selection (``POST /v1/monitors/select``: from chunk
records when a body carries them) and the experiment's tables list every registered metric.
"""

from __future__ import annotations

import importlib
import pkgutil
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, ClassVar, NamedTuple

import numpy as np

from safecontract.proxy.monitors.config import MonitorConfig

__all__ = [
    "FAMILIES",
    "RECORDS",
    "ChunkView",
    "FittedFamily",
    "MonitorFamily",
    "MonitorSet",
    "families",
    "families_for",
    "metric_names",
    "offline_metrics",
    "register",
    "unregister",
]

#: The package whose modules define the built-in families: imported on first use of the registry, so that
#: ``import safecontract.proxy`` stays light and a new family module needs no list to be added to.
_PACKAGE = "safecontract.proxy.monitors"

#: What a family may read beyond the executed stream (``MonitorFamily.needs``), i.e. what an episode's
#: record must carry for its metrics to be computed offline: ``chunks`` = the chunk boundaries (which
#: executed steps arrived together), ``tail`` = each raw chunk's unexecuted steps (``raw[K:]``, also of
#: ``previous_raw``), ``state`` = the observed state per chunk, ``timing`` = the arrival time per chunk,
#: ``observation`` = the observation values a family names (``observation_keys``) per chunk, ``samples`` = the
#: policy's N samples of each chunk (``ChunkView.samples``, only when the proxy asks for them: ``samples: N``).
#: The guard has all six (``samples`` when it is given them); a record of executed actions only has none of them.
RECORDS: tuple[str, ...] = ("chunks", "tail", "state", "timing", "observation", "samples")


class ChunkView(NamedTuple):
    """What the proxy sees for one chunk, as a monitor receives it (immutable; arrays are read-only by
    contract). A NamedTuple: the guard builds one per chunk, and a tuple costs a fifth of a frozen dataclass.

    executed: (K, D) float64, the raw steps the robot executes (what the policy asked for; K >= 1).
    raw: (H, D) float64, the whole raw chunk, its unexecuted tail included (H >= K); ``executed`` is
        ``raw[:K]``.
    previous_raw: (H', D) float64, the previous chunk's raw of this episode, None at its first chunk.
    previous_executed: K of the previous chunk (0 when there is none).
    state: (S,) float64, the robot's observed state at this chunk's request (``obs[contract.state_key]``),
        None when the contract names no state key or the observation had no usable one.
    step_start: episode step index of ``executed[0]``.
    chunk_index: episode chunk index.
    received_at: the request's arrival in seconds (``time.perf_counter`` clock), None when unknown.
    observation: ``{key: float64 array}``, the robot's values at this chunk's request of the observation keys
        the families read (``MonitorSet.observation_keys``), None when none were asked for or given.
    samples: (N, H, D) float64, the policy's N answers to this chunk's observation (``samples[0]`` = ``raw``, a
        missing sample all NaN; ``proxy/service/samples.py``), None when the proxy asked for one only.
    """

    executed: np.ndarray
    raw: np.ndarray
    previous_raw: np.ndarray | None = None
    previous_executed: int = 0
    state: np.ndarray | None = None
    step_start: int = 0
    chunk_index: int = 0
    received_at: float | None = None
    observation: Mapping[str, np.ndarray] | None = None
    samples: np.ndarray | None = None


class MonitorFamily(ABC):
    """One family of monitors: per-episode state, updated a chunk at a time (one session, one thread).

    ``name``: the family's registry name; ``metrics``: the names of the values it reports, each a
    finite float oriented higher = more failure-like (its least failure-like value when there is no
    evidence yet). ``__init__`` receives the monitors' thresholds, the action dimension D, the guard
    backend ("auto" | "numpy" | "numba", see ``safecontract.proxy.jit``) and the family's fitted parameters
    (``fit``'s JSON-safe dict, stored in ``contract.metadata["monitor_params"][name]``; None = not fitted:
    a family that needs them then reports its no-evidence values).
    """

    name: ClassVar[str]
    metrics: ClassVar[tuple[str, ...]]
    #: The records (``RECORDS``) its metrics read beyond the executed stream; empty = ``executed`` only,
    #: whatever the chunking. Selection reports a family whose needs a body does not carry as unavailable.
    needs: ClassVar[frozenset[str]] = frozenset()
    #: False for an instance with nothing to compute (a family that needs fitted params and has none): a
    #: MonitorSet then never calls its ``update`` and reports its no-evidence ``values()`` as they are.
    live: bool = True

    def __init__(self, config: MonitorConfig, dim: int, *, backend: str = "auto",
                 params: Mapping[str, Any] | None = None) -> None:
        self.config = config
        self.dim = dim
        self.backend = backend
        self.params = params
        self.reset()

    @classmethod
    def fit(cls, episodes: Sequence[Sequence[ChunkView]], config: MonitorConfig, *,
            observation_keys: Sequence[str] | None = None, seed: int = 0) -> dict[str, Any] | None:
        """Parameters fitted on a policy's own in-distribution rollouts (each episode: its ChunkViews in
        order), JSON-safe and bounded in size; None for a family that needs no fit (the default)."""
        return None

    def observation_keys(self) -> tuple[str, ...]:
        """The observation keys this instance reads (``ChunkView.observation``); none by default."""
        return ()

    @abstractmethod
    def reset(self) -> None:
        """Start a new episode."""

    @abstractmethod
    def update(self, view: ChunkView) -> None:
        """Add one chunk (the guard calls it once per chunk the robot received, in order)."""

    @abstractmethod
    def values(self) -> dict[str, float]:
        """``{metric: value}`` for every name in ``metrics``, over the episode so far."""

    @classmethod
    def episode(cls, chunks: Sequence[ChunkView], config: MonitorConfig, dim: int, *,
                backend: str = "numpy", params: Mapping[str, Any] | None = None) -> dict[str, float]:
        """The metrics of one recorded episode (its chunks in order, ``previous_raw`` filled in).

        The default streams the chunks through a fresh instance, so offline equals streaming exactly; a
        family with a literal whole-episode reference may return that instead (equal to rounding)."""
        family = cls(config, dim, backend=backend, params=params)
        for view in chunks:
            family.update(view)
        return dict(family.values())


class FittedFamily(MonitorFamily):
    """A family whose metrics need parameters fitted on a policy's own rollouts (``fit``), read from the
    observation keys those name. Without params it is idle (``live`` False: its no-evidence values). A
    subclass implements ``_load(params, dim)``: read and check the params (a stored contract's: anything may be
    wrong with them; KeyError / TypeError / ValueError become "malformed NAME params"), setting ``self._keys``."""

    _keys: tuple[str, ...] = ()

    def __init__(self, config: MonitorConfig, dim: int, *, backend: str = "auto",
                 params: Mapping[str, Any] | None = None) -> None:
        self._fitted = self.live = params is not None
        if params is not None:
            try:
                self._load(params, dim)
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"malformed {self.name} params: {exc}") from None
        super().__init__(config, dim, backend=backend, params=params)

    @abstractmethod
    def _load(self, params: Mapping[str, Any], dim: int) -> None:
        """Read and check the fitted params."""

    def observation_keys(self) -> tuple[str, ...]:
        return self._keys if self._fitted else ()


#: name -> family class: the built-in ones by module name, then plugins in registration order.
FAMILIES: dict[str, type[MonitorFamily]] = {}
_builtins_loaded = False


def register(cls: type[MonitorFamily]) -> type[MonitorFamily]:
    """Class decorator: add a family to the registry. Refuses a second family of the same name (unless it
    is the same class re-imported) and a metric name another family already reports."""
    if not (isinstance(cls, type) and issubclass(cls, MonitorFamily)):
        raise TypeError(f"@register takes a MonitorFamily subclass, got {cls!r}")
    name, metrics = getattr(cls, "name", None), getattr(cls, "metrics", None)
    if not isinstance(name, str) or not name or not isinstance(metrics, tuple) or not metrics:
        raise TypeError(f"{cls.__name__} needs a non-empty str `name` and a non-empty tuple `metrics`")
    needs = cls.needs
    if not isinstance(needs, frozenset) or not needs <= set(RECORDS):
        raise TypeError(f"{cls.__name__}.needs must be a frozenset of {RECORDS}, got {needs!r}")
    old = FAMILIES.get(name)
    if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"a monitor family named {name!r} is registered already ({old.__module__}.{old.__qualname__})")
    taken = {m: f for f, c in FAMILIES.items() if f != name for m in c.metrics}
    clash = sorted(set(metrics) & set(taken))
    if clash:
        raise ValueError(f"{cls.__name__} reports {clash}, already reported by family {taken[clash[0]]!r}")
    FAMILIES[name] = cls
    return cls


def unregister(name: str) -> type[MonitorFamily]:
    """Remove a family from the registry (a plugin unloaded, a test's throwaway family); returns its class.
    Guards built afterwards no longer run it. Raises ValueError for an unknown name."""
    _load_builtins()
    if name not in FAMILIES:
        raise ValueError(f"unknown monitor family {name!r}; registered: {', '.join(FAMILIES)}")
    return FAMILIES.pop(name)


def _load_builtins() -> None:
    global _builtins_loaded
    if not _builtins_loaded:
        for info in pkgutil.iter_modules(importlib.import_module(_PACKAGE).__path__):
            if not info.name.endswith("_numba"):   # compiled kernels import numba; jit.py loads them
                importlib.import_module(f"{_PACKAGE}.{info.name}")
        # Built-in families first, by module name, whichever module was imported first; then the plugins in
        # registration order (a stable sort): reports list metrics in the same order in every process.
        own = f"{_PACKAGE}."
        ordered = sorted(FAMILIES.values(),
                         key=lambda c: (0, c.__module__) if c.__module__.startswith(own) else (1, ""))
        FAMILIES.clear()
        FAMILIES.update((c.name, c) for c in ordered)
        _builtins_loaded = True


def families(names: Iterable[str] | None = None) -> tuple[type[MonitorFamily], ...]:
    """The registered families (all, or those named, in that order). Raises ValueError for an unknown name."""
    _load_builtins()
    if names is None:
        return tuple(FAMILIES.values())
    out = []
    for n in names:
        if n not in FAMILIES:
            raise ValueError(f"unknown monitor family {n!r}; registered: {', '.join(FAMILIES)}")
        out.append(FAMILIES[n])
    return tuple(out)


_registered = families  # (MonitorSet's parameter of the same name shadows the function)


def metric_names(names: Iterable[str] | None = None) -> tuple[str, ...]:
    """Every metric the families (all, or those named) report, in registry order."""
    return tuple(m for cls in families(names) for m in cls.metrics)


def families_for(records: Iterable[str]) -> tuple[str, ...]:
    """Names of the registered families computable from an episode record carrying ``records``
    (a subset of ``RECORDS``; the executed stream is always there), in registry order."""
    have = frozenset(records)
    unknown = sorted(have - set(RECORDS))
    if unknown:
        raise ValueError(f"unknown records {unknown}; known: {', '.join(RECORDS)}")
    return tuple(cls.name for cls in families() if cls.needs <= have)


class MonitorSet:
    """The families a guard runs for one session: one instance of each, fed the same ChunkView.

    families: registry names (None = every registered family at construction time). params: the fitted
    parameters by family name (``contract.metadata["monitor_params"]``); a family without an entry gets None.
    records: what the stream will carry (``RECORDS``, default all): a family that needs another is idle.
    """

    def __init__(self, config: MonitorConfig, dim: int, *, backend: str = "auto",
                 families: Sequence[str] | None = None, params: Mapping[str, Mapping[str, Any]] | None = None,
                 records: Iterable[str] = RECORDS) -> None:
        self.config = config
        self.dim = dim
        params = params or {}
        self.members: tuple[MonitorFamily, ...] = tuple(cls(config, dim, backend=backend, params=params.get(cls.name))
                                                        for cls in _registered(families))
        keys: dict[str, None] = {}
        for m in self.members:
            keys.update(dict.fromkeys(m.observation_keys()))
        #: the observation keys the members read, in order (what the proxy extracts from each request)
        self.observation_keys: tuple[str, ...] = tuple(keys)
        have = frozenset(records)
        self._live = tuple(m for m in self.members if m.live and m.needs <= have)
        self._values: dict[str, float] = {}
        self._n = 0
        self.reset()

    def reset(self) -> None:
        for m in self.members:
            m.reset()
        self._n = 0
        self._values = self._template = self._collect(self.members)  # idle members' values never change

    @property
    def n_steps(self) -> int:
        """Executed steps seen since the last reset."""
        return self._n

    def update(self, view: ChunkView) -> dict[str, float]:
        """Feed one chunk to every family; returns the current values of all their metrics (a dict the
        set never changes again: treat it as read-only)."""
        live = self._live
        for m in live:
            m.update(view)
        self._n += view.executed.shape[0]
        values = dict(self._template)   # every metric in registry order; then the live members' new values
        for m in live:
            values.update(m.values())
        self._values = values
        return values

    def values(self) -> dict[str, float]:
        return dict(self._values)

    @staticmethod
    def _collect(members: Sequence[MonitorFamily]) -> dict[str, float]:
        out: dict[str, float] = {}
        for m in members:
            out.update(m.values())
        return out


def offline_metrics(chunks: Sequence[ChunkView], config: MonitorConfig | None = None, *, dim: int | None = None,
                    families: Sequence[str] | None = None, backend: str = "numpy",
                    params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, float]:
    """Per-episode metrics of an episode's recorded chunks, from the same families the guard streams.

    chunks: the episode's ChunkViews in order (``previous_raw`` / ``previous_executed`` are filled in here
    from the order where a view has none). families: registry names (None = every registered family).
    Each family's ``episode`` computes its metrics (the streaming definition, or its literal reference).
    """
    if dim is None:
        if not chunks:
            raise ValueError("offline_metrics of an empty episode needs dim")
        dim = int(chunks[0].raw.shape[1])
    views: list[ChunkView] = []
    prev: ChunkView | None = None
    for view in chunks:
        if prev is not None and view.previous_raw is None:
            view = view._replace(previous_raw=prev.raw, previous_executed=prev.executed.shape[0])
        views.append(view)
        prev = view
    cfg = config or MonitorConfig()
    out: dict[str, float] = {}
    params = params or {}
    for cls in _registered(families):
        out.update(cls.episode(views, cfg, dim, backend=backend, params=params.get(cls.name)))
    return out
