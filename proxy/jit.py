"""Optional compiled kernels (numba) for the guard's hot path: availability, loading, warm-up.

The guard core never needs numba. Every compiled kernel has a numpy reference that it must equal
(``tests/test_kernels.py``): enforcement, violation records, p-values, soft-tier counts and the
alarm statistics exactly; the monitors' float sums to rounding (they add in another order).

Backends (``SafetyGuard(..., backend=...)``):

``numpy``  the reference implementations only (always available).
``numba``  the compiled kernels; the guard loads them at construction (waits for them), and raises
           ValueError when numba is not installed.
``auto``   (default) the compiled kernels once they are loaded, the numpy path until then. The first
           ``auto`` guard of a process starts loading them in a background thread when numba's
           on-disk cache already holds them (:func:`cached`: a load takes about a second), so no
           load ever lands on a robot's chunk. It never compiles them implicitly (tens of seconds
           of CPU on a small machine, which would slow everything else in a fresh test or
           service process): compile once with :func:`warm_up` (``python -m safecontract.proxy.jit``,
           at service start, in an image build), or with ``SAFECONTRACT_JIT=compile`` let ``auto``
           compile in the background. ``SAFECONTRACT_JIT=0`` (or off/false/no) makes ``auto`` mean
           numpy; a missing numba does too.

Nothing here imports numba at module import: ``import safecontract.proxy`` and the CLI stay light.
Kernel modules (``KERNEL_MODULES``: ``numba_kernels.py`` and ``*_numba.py`` in the concept folders) import
numba at their top and are imported only by :func:`warm_up`.
numba's on-disk cache is keyed by the file of each compiled function, so a kernel calls only
kernels of its own module (a change in another file would not invalidate its cached code).
Their inputs are normalised by the callers (C-contiguous, writable float64 / int64 arrays), so a
kernel is compiled for one signature only and never recompiles on the hot path.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import threading
import time
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = ["BACKENDS", "available", "cached", "computes", "kernels", "ready", "request", "select", "warm_up"]

BACKENDS: tuple[str, ...] = ("auto", "numpy", "numba")
ENV = "SAFECONTRACT_JIT"
#: Modules holding compiled kernels; each has ``warm() -> None`` that runs every kernel once.
KERNEL_MODULES: tuple[str, ...] = ("enforcement.numba_kernels", "monitors.action_stream_numba", "alarm.numba_kernels")
#: The entry kernel of each module (what :func:`cached` looks for in numba's cache).
_ENTRY = {"enforcement.numba_kernels": "enforce_kernel", "monitors.action_stream_numba": "monitors_kernel",
          "alarm.numba_kernels": "observe_kernel"}

_lock = threading.Lock()
_done = threading.Event()
_thread: threading.Thread | None = None
_kernels: ModuleType | None = None
_result: dict[str, Any] = {}
#: (kind, name) pairs the loaded kernels declare they compute: each kernel module's ``COMPUTES``
#: ``{"monitor": (family names), "mode": (mode names)}``; anything not declared runs its numpy reference.
_computes: frozenset[tuple[str, str]] = frozenset()


def _disabled() -> bool:
    return os.environ.get(ENV, "").strip().lower() in ("0", "off", "false", "no")


def available() -> bool:
    """True when the compiled kernels can be used: numba is installed and ``SAFECONTRACT_JIT`` allows it."""
    return not _disabled() and importlib.util.find_spec("numba") is not None


def ready() -> bool:
    """True once the kernels are loaded (compiled or read from numba's cache) and have run once."""
    return _kernels is not None


def kernels() -> ModuleType | None:
    """The namespace of loaded kernels (attributes of every ``KERNEL_MODULES`` module), or None if not ready."""
    return _kernels


def computes(kind: str, name: str) -> bool:
    """True when the loaded kernels declare that they compute ``name`` of ``kind`` ("monitor" or "mode").

    False while the kernels are not loaded, and always for a monitor family or mode no kernel declares:
    the caller then runs the numpy reference (a new family or mode works before anyone writes a kernel)."""
    return (kind, name) in _computes


def select(backend: str) -> str:
    """Validate a backend name and get its kernels coming: ``auto`` starts the background load,
    ``numba`` waits for it. Raises ValueError for an unknown name, or ``numba`` without (working) numba."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown guard backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "numba":
        if not available():
            why = f"{ENV}={os.environ.get(ENV)!r} disables it" if _disabled() else "numba is not installed"
            raise ValueError(f"guard backend 'numba' is unavailable: {why} (pip install numba, or use backend='auto')")
        result = warm_up()
        if _kernels is None:
            raise ValueError(f"guard backend 'numba' failed to load its kernels: {result.get('error')}")
    elif backend == "auto":
        request()
    return backend


def cached() -> bool:
    """True when numba's on-disk cache holds every entry kernel (in-tree ``__pycache__``,
    ``NUMBA_CACHE_DIR`` or the user-wide cache), so loading them needs no compile. A heuristic: an
    entry left by an older source is recompiled on load."""
    user_dir = os.environ.get("NUMBA_CACHE_DIR")  # when set, numba uses it alone
    proxy_dir = Path(__file__).resolve().parent
    user_wide = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "numba"
    roots = [Path(user_dir)] if user_dir else [user_wide]
    for mod, fn in _ENTRY.items():
        folder, _, stem = mod.rpartition(".")
        pattern = f"{stem}.{fn}-*.nbi"  # numba names a cache entry after the kernel's file and function
        here = proxy_dir / folder / "__pycache__"
        if not user_dir and here.is_dir() and any(here.glob(pattern)):
            continue
        if not any(r.is_dir() and any(r.rglob(pattern)) for r in roots):
            return False
    return True


def request(*, compile_: bool | None = None) -> None:
    """Start loading the kernels in a background thread, once per process (no-op when unavailable).

    ``compile_``: also when they are not cached yet (default: only with ``SAFECONTRACT_JIT=compile``).
    The thread is not a daemon: an interpreter that exits during a first compile waits for it
    (stopping a compiler half-way at shutdown is what must not happen).
    """
    global _thread
    if _kernels is not None or not available():
        return
    if compile_ is None:
        compile_ = os.environ.get(ENV, "").strip().lower() == "compile"
    if _thread is None and not compile_ and not cached():
        return
    with _lock:
        if _thread is None:
            _thread = threading.Thread(target=_load, name="safecontract-jit-warm-up", daemon=False)
            _thread.start()


def warm_up(timeout: float | None = None) -> dict[str, Any]:
    """Load the kernels now (or wait for the background load) and report what it cost.

    Returns ``{"backend": "numba" | "numpy", "seconds": float, "import_s": float, "error": str | None}``:
    ``seconds`` is the load time of the kernels (compile, or numba-cache load, plus one run of each),
    measured once per process; ``backend`` is "numpy" when numba is unavailable or failed.
    """
    if not available():
        return {"backend": "numpy", "seconds": 0.0, "import_s": 0.0, "error": "unavailable"}
    request(compile_=True)
    _done.wait(timeout)
    return dict(_result) if _done.is_set() else {"backend": "numpy", "seconds": None, "error": "still loading"}


def _load() -> None:
    global _kernels, _computes
    t0 = time.perf_counter()
    try:
        import numba  # noqa: F401  (timed apart: most of a warm load is this import)

        t1 = time.perf_counter()
        ns = ModuleType("safecontract.proxy.jit.kernels")
        declared: set[tuple[str, str]] = set()
        for name in KERNEL_MODULES:
            mod = importlib.import_module(f"safecontract.proxy.{name}")
            mod.warm()
            for attr in getattr(mod, "__all__", ()):
                setattr(ns, attr, getattr(mod, attr))
            declared.update((kind, n) for kind, names in getattr(mod, "COMPUTES", {}).items() for n in names)
        _computes = frozenset(declared)
        _result.update(backend="numba", seconds=time.perf_counter() - t0, import_s=t1 - t0, error=None)
        _kernels = ns
    except Exception as exc:  # noqa: BLE001  (any failure leaves the numpy path in place, and says why)
        _result.update(backend="numpy", seconds=time.perf_counter() - t0, import_s=0.0,
                       error=f"{type(exc).__name__}: {exc}")
    finally:
        _done.set()


def _after_fork_in_child() -> None:
    # A forked child must not wait for a thread that does not exist in it.
    global _thread
    if _kernels is None:
        _thread = None
        _done.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


if __name__ == "__main__":  # python -m safecontract.proxy.jit: compile (or load) the kernels, say what it cost
    print(json.dumps(warm_up()))
