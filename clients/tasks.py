"""The SimTask interface (DESIGN.md "Simulated tasks") and the task factory.

A SimTask wraps one simulated robot. Its observations are what goes on the wire to the policy
server (str keys, numpy values); its actions are (D,) arrays in env units. Implementations live in
``clients/pusht.py`` and ``clients/aloha.py`` and are imported lazily, so asking for PushT
never imports MuJoCo and vice versa.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np


@runtime_checkable
class SimTask(Protocol):
    """One simulated robot with episodes of at most ``max_steps`` control steps."""

    name: str  # "pusht", "aloha-transfer-cube", "aloha-insertion"
    action_dim: int
    max_steps: int  # 300 for both (gym TimeLimit)

    def reset(self, seed: int) -> dict:
        """Exactly ONE seeded env reset; returns the wire observation."""
        ...

    def step(self, action: np.ndarray) -> tuple[dict, bool, dict]:
        """Apply a (action_dim,) action: (observation, done, info{"success", "coverage"?, ...})."""
        ...

    def robot_profile(self) -> dict:
        """{"name", "joint_names", "lower", "upper", "source": "mjcf"|"env", "state_key", ...}.

        ``state_key``: the observation key holding the robot's current position in action units
        (clients/robot_profile.py), or None when the robot does not observe it.
        """
        ...

    def close(self) -> None:
        ...


def camera_frame(task: SimTask) -> tuple[str, np.ndarray] | None:
    """(observation key, (H, W, 3) uint8 frame) of a task that can render itself, else None.

    Optional part of a SimTask: ``camera_key`` (str) and ``render_frame()``; PushT and ALOHA have both.
    The episode runner asks for a frame only for the observations that start a chunk (``camera``).
    """
    render = getattr(task, "render_frame", None)
    key = getattr(task, "camera_key", None)
    if not callable(render) or not isinstance(key, str):
        return None
    return key, render()


# The one home of the task names: name -> (module, class, fixed constructor kwargs).
TASKS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "pusht": ("safecontract.clients.pusht", "PushTTask", {}),
    "aloha-transfer-cube": ("safecontract.clients.aloha", "AlohaTask", {"task": "aloha-transfer-cube"}),
    "aloha-insertion": ("safecontract.clients.aloha", "AlohaTask", {"task": "aloha-insertion"}),
}


def make_task(name: str, **kw: Any) -> SimTask:
    """Build a task by name; extra keyword arguments go to its constructor (e.g. ``obs_keys``).

    ``shift`` (a ``clients.shifts.Shift`` or its text, e.g. ``"block_scale=1.4"``): the shifted world to
    run in; only PushT has shifts.

    Raises ValueError for an unknown name, a shift on a task without shifts, and ValueError naming the
    missing piece when the task's module or its dependencies are not installed.
    """
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")
    if "shift" in kw and (kw["shift"] is None or kw["shift"] == ""):
        kw.pop("shift")  # no shift: every task accepts that, the ones without shifts too
    if "shift" in kw:
        from safecontract.clients.shifts import check_task

        check_task(name, [kw["shift"]])
    module_name, cls_name, fixed = TASKS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise ValueError(f"task {name!r} is unavailable: cannot import {exc.name!r} ({exc})") from exc
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise ValueError(f"task {name!r} is unavailable: {module_name} has no {cls_name}")
    return cls(**{**fixed, **kw})
