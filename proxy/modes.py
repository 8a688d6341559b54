"""The enforcement modes: their one home (no numpy, so the CLI can offer them as choices cheaply).

- ``monitor``: never changes an action (non-finite/shape/dtype faults are still held);
- ``clip``: per step, clip to bounds, clamp the velocity, re-clip;
- ``scale``: per step, clip the target, then shrink the whole delta vector (direction kept);
- ``reject``: any violation replaces the whole chunk with a hold.

`safecontract.proxy.enforce.Enforcer` dispatches on these names through a table that raises on any
other name; adding a mode means adding it here and one entry in that table.
"""

from __future__ import annotations

MODES: tuple[str, ...] = ("monitor", "clip", "scale", "reject")


def check_mode(mode: str) -> str:
    """Return `mode` if it is one of MODES, else raise ValueError naming the choices."""
    if mode not in MODES:
        raise ValueError(f"unknown enforcement mode {mode!r}; choose one of {', '.join(MODES)}")
    return mode
