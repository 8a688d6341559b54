"""The enforcement modes: one class per mode, and the one registry of them (no numpy here, so the CLI,
the service config and the experiment can offer and check mode names cheaply).

A mode says what :class:`~safecontract.proxy.enforcement.enforcer.Enforcer` does with a finite,
well-shaped chunk that breaks a hard limit; the enforcer asks the mode's properties and never compares
names. Invalid chunks (NaN/Inf, wrong shape, non-real dtype) are held in every mode, and compliant chunks
pass bit-identical in every mode (the enforcer does both before a mode is asked). Adding a mode is one
module plus its test:

    import numpy as np

    from safecontract.proxy.enforcement.modes import Mode, register_mode
    from safecontract.proxy.enforcement.numpy_kernels import clip_chunk

    @register_mode
    class HalveMode(Mode):
        # a violating chunk goes half as far from the last executed action, within clip mode's limits
        name = "halve"

        def correct(self, raw, hist, lim):
            start = hist[-1] if len(hist) else raw[0]
            target = (start + 0.5 * (raw - start)).astype(lim.out_dtype).astype(np.float64)
            return clip_chunk(target, hist, lim)

Once its module is imported (in the process, before the CLI builds its parser), ``--mode halve``,
``ProxyConfig(mode="halve")`` and ``SafetyGuard(contract, "halve")`` accept it. It runs on the numpy
reference; a compiled kernel computes only the modes its module declares (``COMPUTES["mode"]`` in
``numba_kernels.py``, read through ``safecontract.proxy.jit.computes``), so a mode works before anyone
writes a kernel for it.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, ClassVar

if TYPE_CHECKING:
    import numpy as np

    from safecontract.proxy.enforcement.numpy_kernels import Limits

__all__ = ["ClipMode", "Mode", "MonitorMode", "RejectMode", "ScaleMode", "check_mode", "get_mode", "mode_names",
           "register_mode", "unregister_mode"]

_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")


class Mode:
    """One enforcement mode (stateless: the registry holds one instance, shared by every enforcer).

    ``name``: its registry name, lower-case ``[a-z][a-z0-9_]*`` (what ``--mode`` and the config name).
    ``changes_actions``: False for a mode that only records: its actions are always the raw chunk,
    bit-identical, and a hold (of an invalid chunk) repeats the last executed action as it was, out of
    bounds or not (the robot is there already; moving it "into bounds" would not be a hold).
    ``holds_on_violation``: True for a mode that replaces a chunk with any hard violation by a hold at
    the last safe action (the chunk's own horizon).
    Any other mode corrects: :meth:`correct`.
    """

    name: ClassVar[str]
    changes_actions: ClassVar[bool] = True
    holds_on_violation: ClassVar[bool] = False

    def correct(self, raw: np.ndarray, hist: np.ndarray, lim: Limits) -> np.ndarray:
        """The corrected chunk: (H, D) float64 from ``raw`` (H, D) float64, a finite chunk with at least
        one hard violation, and ``hist`` (k <= 3, D) float64, the carried executed actions, oldest first.

        Every returned action must be finite, within ``[lim.lo, lim.hi]`` and within ``lim.v`` of its
        predecessor (``hist[-1]`` for the first), and representable in ``lim.out_dtype`` (the enforcer
        casts to it; ``numpy_kernels.clip_chunk`` on a rounded target gives all of that). The numpy
        reference; a compiled kernel may compute the same (``numba_kernels.COMPUTES``).
        """
        raise NotImplementedError(f"mode {self.name!r} corrects chunks but defines no correct()")


#: name -> the mode's one instance, in registration order (the built-in modes first).
_MODES: dict[str, Mode] = {}


def register_mode(cls: type[Mode]) -> type[Mode]:
    """Class decorator: add a mode to the registry. Refuses a name another mode has (unless it is the
    same class re-imported), a malformed name, and a correcting mode without ``correct``."""
    if not (isinstance(cls, type) and issubclass(cls, Mode)):
        raise TypeError(f"register_mode takes a Mode subclass, got {cls!r}")
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not _NAME.match(name):
        raise TypeError(f"{cls.__name__}.name must be a lower-case name ([a-z][a-z0-9_]*), got {name!r}")
    if cls.holds_on_violation and not cls.changes_actions:
        raise TypeError(f"{cls.__name__}: a mode that holds on a violation changes actions")
    if cls.changes_actions and not cls.holds_on_violation and cls.correct is Mode.correct:
        raise TypeError(f"{cls.__name__} changes actions and does not hold: it needs correct()")
    old = _MODES.get(name)
    if old is not None and (type(old).__module__, type(old).__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"an enforcement mode named {name!r} is registered already "
                         f"({type(old).__module__}.{type(old).__qualname__})")
    _MODES[name] = cls()
    return cls


def unregister_mode(name: str) -> None:
    """Remove a registered mode (a built-in one cannot be). Enforcers built with it keep working."""
    if name in _BUILTIN:
        raise ValueError(f"{name!r} is a built-in enforcement mode; it cannot be unregistered")
    _MODES.pop(check_mode(name))


def mode_names() -> tuple[str, ...]:
    """The registered mode names, in registration order (the built-in ones first)."""
    return tuple(_MODES)


def check_mode(mode: str) -> str:
    """Return ``mode`` if it names a registered mode, else raise ValueError naming the choices."""
    if not isinstance(mode, str) or mode not in _MODES:
        raise ValueError(f"unknown enforcement mode {mode!r}; choose one of {', '.join(_MODES)}")
    return mode


def get_mode(mode: str) -> Mode:
    """The registered mode of that name (ValueError naming the choices for any other)."""
    return _MODES[check_mode(mode)]


# ---------------------------------------------------------------------- the built-in modes
@register_mode
class MonitorMode(Mode):
    """Never changes a valid chunk (a bit-identical copy); only records its violations."""

    name = "monitor"
    changes_actions = False


@register_mode
class ClipMode(Mode):
    """The paper's rule, step by step: clip to bounds, clamp each joint's delta against the **enforced**
    predecessor to ``±max_delta`` (and, with ``max_accel``, to the acceleration window and the braking
    envelope), re-clip (the re-clip only matters when the predecessor itself is out of bounds, e.g.
    after ``Enforcer.reset`` with an out-of-bounds robot state)."""

    name = "clip"

    def correct(self, raw: np.ndarray, hist: np.ndarray, lim: Limits) -> np.ndarray:
        from safecontract.proxy.enforcement.numpy_kernels import clip_chunk  # numpy, imported on first use

        return clip_chunk(raw, hist, lim)


@register_mode
class ScaleMode(Mode):
    """Clip the target to bounds, then shrink the whole delta vector by one factor
    ``min(1, min_j max_delta_j / |δ_j|)`` so the direction of motion is kept (MoveIt Servo style). With
    an acceleration limit the factor is also limited to keep every joint within it; when no common factor
    can (a joint must keep moving while another must stop) the step falls back to clip mode's per-joint
    clamp and the direction is not kept."""

    name = "scale"

    def correct(self, raw: np.ndarray, hist: np.ndarray, lim: Limits) -> np.ndarray:
        from safecontract.proxy.enforcement.numpy_kernels import scale_chunk  # numpy, imported on first use

        return scale_chunk(raw, hist, lim)


@register_mode
class RejectMode(Mode):
    """Any violation (of any kind) replaces the whole chunk by a hold at the last safe action."""

    name = "reject"
    holds_on_violation = True


_BUILTIN: frozenset[str] = frozenset(_MODES)
