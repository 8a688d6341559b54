"""Shifted worlds for PushT: one ``Shift`` (kind = value), parsed from text and applied to the task.

A shift changes the world the robot runs in; the policy server and the proxy are not told of it. A
world is the in-distribution env (no shift) or the env under exactly one shift. Kinds (units: px, s,
control steps of 0.1 s):

* ``block_scale=S``: the T built S times its size (gym-pusht's ``add_tee(scale=30*S)`` instead of 30):
  its shapes, mass distribution (inertia), the 8 keypoints in the observation, and the goal T (the env
  draws and scores the goal from the block's own shapes), so coverage is measured against the scaled
  goal, as in STAC. 0.25 <= S <= 3, S != 1.
* ``damping=D``: gym-pusht's own ``damping`` (the pymunk ``Space.damping``): a free body keeps the
  fraction D of its velocity per second (``v <- v * D**dt`` every 0.01 s substep). The env default 0
  is quasi-static: the velocity is zeroed every substep, so the T moves only while it is pushed and
  stops at once. ``damping=0.5`` halves a free T's speed every second (100 px/s -> 50 px/s after
  1 s): it keeps sliding after a push (tests/test_shifts.py measures both). 0 < D <= 1 (1 = no
  damping: frictionless sliding).
* ``cog=DX,DY``: gym-pusht's ``block_cog``: the T's centre of gravity at (DX, DY) px in the block frame
  (origin at the middle of the bar's outer edge, the one away from the stem; stem along +y). The T's
  own is (0, 45), the mean of its two rectangles' centroids, so ``cog=0,45`` is not a shift and is
  refused.
* ``push`` or ``push=V``: a shove of the block at one step drawn from the episode seed (uniform in
  ``PUSH_STEPS``), in a direction drawn from the seed: for that control step (10 substeps) the block's
  velocity gets V px/s added after every substep's integration (default ``DEFAULT_PUSH``). In the
  quasi-static default world it moves about V * 0.1 px and stops; with damping it slides on.
* ``obs_noise=SIGMA``: Gaussian noise (std SIGMA px, seeded by the episode seed) on the observed state
  the policy receives: ``observation.state`` (agent xy), ``observation.environment_state`` (the 16
  keypoint coordinates) and the positions in ``sim_state`` (its angle is left exact: radians are not px).
* ``obs_delay=K``: the policy receives the observation of K steps ago (of step 0 for the first K steps).

Neither sensing shift touches the world itself, the reward, the coverage, or the camera frame
(``render_frame``, the dashboard's view), which always show the true scene. Shifts apply to PushT
only (``check_task``). The same seed and the same shift give the same episode.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Tasks that accept a shift (the ones whose world this module knows how to change).
SHIFT_TASKS: tuple[str, ...] = ("pusht",)
#: Default shove of ``push`` (px/s, for one control step: ~50 px of travel in the quasi-static world).
DEFAULT_PUSH = 500.0
#: The push happens at a step in [first, last) drawn from the episode seed: after the start and within
#: the scripted expert's typical episode (it needs 80-150 steps), so the shove lands mid-task.
PUSH_STEPS: tuple[int, int] = (20, 100)
#: The T's own centre of gravity in the block frame at scale 1 (px): gym-pusht's add_tee.
TEE_COG = (0.0, 45.0)
TEE_SCALE = 30.0  # gym-pusht's add_tee default (px per unit of the T)
# Salts of the per-episode random streams, so push and noise never share draws with each other or the env.
_PUSH_SALT = 0x5055_5348
_NOISE_SALT = 0x4E4F_4953
NOISY_KEYS = ("observation.state", "observation.environment_state")

#: kind -> one line of help (the CLI's --help lists these).
KINDS: dict[str, str] = {
    "block_scale": "block_scale=S: the T (and the goal T, so coverage too) built S times its size, "
                   "0.25 <= S <= 3",
    "damping": "damping=D: gym-pusht's damping, a free T keeps D of its velocity per second "
               "(default 0: it stops when not pushed; 0.5: it slides on after a push), 0 < D <= 1",
    "cog": "cog=DX,DY: gym-pusht's block_cog, the T's centre of gravity in the block frame in px "
           "(its own is 0,45)",
    "push": f"push[=V]: a shove of the block, V px/s for one step (default {DEFAULT_PUSH:g}), at a step in "
            f"[{PUSH_STEPS[0]}, {PUSH_STEPS[1]}) and in a direction drawn from the episode seed",
    "obs_noise": "obs_noise=SIGMA: seeded Gaussian noise, std SIGMA px, on the state the policy observes",
    "obs_delay": "obs_delay=K: the policy observes the state of K steps ago",
}

Value = float | int | tuple[float, float]


def shift_help(lead: str) -> str:
    """The --shift help of a command: ``lead`` then one clause per kind (no % signs: argparse formats it)."""
    return lead + " Kinds: " + "; ".join(KINDS.values()) + ". PushT only."


def _num(x: float) -> str:
    """Shortest text that reads back as the same float: 1.4 -> '1.4', 2.0 -> '2'."""
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


def _float(kind: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"shift {kind}: {text!r} is not a number ({KINDS[kind]})") from None
    if not math.isfinite(v):
        raise ValueError(f"shift {kind}: the value must be finite, got {text!r}")
    return v


@dataclass(frozen=True)
class Shift:
    """One shifted world. ``value``: float (block_scale, damping, push px/s, obs_noise px),
    int (obs_delay steps) or (dx, dy) px (cog). Validated on construction."""

    kind: str
    value: Value

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown shift kind {self.kind!r}; choose one of {', '.join(KINDS)}")
        k, v = self.kind, self.value
        if k == "cog":
            if not (isinstance(v, tuple) and len(v) == 2 and all(math.isfinite(float(c)) for c in v)):
                raise ValueError(f"shift cog needs two finite numbers DX,DY, got {v!r}")
            object.__setattr__(self, "value", (float(v[0]), float(v[1])))
            if self.value == TEE_COG:
                raise ValueError("shift cog=0,45 is the T's own centre of gravity (gym-pusht puts it at (0, 45) in the "
                                 "block frame), so that world is the in-distribution one; move it, e.g. cog=0,60")
            return
        if k == "obs_delay":
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 1:
                raise ValueError(f"shift obs_delay needs a whole number of steps >= 1, got {v!r}")
            object.__setattr__(self, "value", int(v))
            return
        if isinstance(v, (bool, tuple)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"shift {k} needs a number, got {v!r}")
        x = float(v)
        if not math.isfinite(x):
            raise ValueError(f"shift {k}: the value must be finite, got {v!r}")
        if k == "block_scale" and not (0.25 <= x <= 3.0 and x != 1.0):
            raise ValueError(f"shift block_scale needs 0.25 <= S <= 3 and S != 1 (1 is no shift), got {x:g}")
        if k == "damping" and not 0.0 < x <= 1.0:
            raise ValueError(f"shift damping needs 0 < D <= 1 (0 is the env's default: no shift; above 1 the "
                             f"space would add energy), got {x:g}")
        if k == "push" and not 0.0 < x <= 10_000.0:
            raise ValueError(f"shift push needs 0 < V <= 10000 px/s, got {x:g}")
        if k == "obs_noise" and not x > 0.0:
            raise ValueError(f"shift obs_noise needs SIGMA > 0 px (0 is no shift), got {x:g}")
        object.__setattr__(self, "value", x)

    @classmethod
    def parse(cls, text: str) -> Shift:
        """``"KIND=VALUE"`` (``"push"`` alone: the default shove) -> Shift; ValueError says what is wrong."""
        if not isinstance(text, str) or not text.strip():
            raise ValueError(f"empty shift; give KIND=VALUE with KIND one of {', '.join(KINDS)}")
        kind, eq, raw = (s.strip() for s in text.strip().partition("="))
        if kind not in KINDS:
            raise ValueError(f"unknown shift kind {kind!r} in {text!r}; choose one of {', '.join(KINDS)}")
        if not eq or not raw:
            if kind == "push":
                return cls("push", DEFAULT_PUSH)
            raise ValueError(f"shift {kind} needs a value: {KINDS[kind]}")
        if kind == "cog":
            parts = [p.strip() for p in raw.split(",")]
            if len(parts) != 2:
                raise ValueError(f"shift cog needs two numbers DX,DY, got {raw!r}")
            return cls("cog", (_float(kind, parts[0]), _float(kind, parts[1])))
        if kind == "obs_delay":
            try:
                return cls(kind, int(raw))
            except ValueError:
                raise ValueError(f"shift obs_delay needs a whole number of steps >= 1, got {raw!r}") from None
        return cls(kind, _float(kind, raw))

    def __str__(self) -> str:
        """The canonical text, e.g. ``block_scale=1.4``, ``cog=0,60``, ``push=500``; parse() reads it back."""
        if self.kind == "cog":
            dx, dy = self.value  # type: ignore[misc]
            return f"cog={_num(dx)},{_num(dy)}"
        if self.kind == "obs_delay":
            return f"obs_delay={int(self.value)}"  # type: ignore[arg-type]
        return f"{self.kind}={_num(self.value)}"  # type: ignore[arg-type]

    @property
    def slug(self) -> str:
        """A folder name for this world: ``shift-block_scale=1.4``, ``shift-cog=0_60``."""
        return "shift-" + str(self).replace(",", "_")

    def env_kwargs(self) -> dict[str, Any]:
        """gym.make keyword arguments of the world shifts gym-pusht has its own knob for."""
        if self.kind == "damping":
            return {"damping": float(self.value)}  # type: ignore[arg-type]
        if self.kind == "cog":
            return {"block_cog": tuple(self.value)}  # type: ignore[arg-type]
        return {}


def as_shift(shift: Shift | str | None) -> Shift | None:
    """A Shift from a Shift, its text, or None/"" (no shift)."""
    if shift is None or isinstance(shift, Shift):
        return shift
    if isinstance(shift, str):
        return Shift.parse(shift) if shift.strip() else None
    raise ValueError(f"a shift must be a Shift or its text, got {type(shift).__name__}")


def parse_shifts(texts: Iterable[str] | None, task: str | None = None) -> list[Shift]:
    """Parse repeated ``--shift`` texts; ValueError on a bad one, the same world twice, or (given ``task``) a
    task that cannot run under a shift (``check_task``)."""
    out: list[Shift] = []
    for text in texts or ():
        s = Shift.parse(text)
        if s in out:
            raise ValueError(f"the shift {s} is given twice")
        out.append(s)
    if task is not None:
        check_task(task, out)
    return out


def check_task(task: str, shifts: Iterable[Shift | str | None]) -> None:
    """ValueError when ``task`` cannot run under a shift (only PushT can)."""
    given = [s for s in shifts if s is not None and str(s).strip()]
    if given and task not in SHIFT_TASKS:
        raise ValueError(f"shifts apply to PushT only: task {task!r} cannot run under "
                         f"{', '.join(str(s) for s in given)}")


def push_schedule(seed: int, magnitude: float = DEFAULT_PUSH) -> tuple[int, np.ndarray]:
    """(step index, (2,) velocity px/s) of the ``push`` shove in the episode of ``seed``.

    The shove acts during the step with this 0-based index (the ``step``-th call of ``task.step``).
    """
    rng = np.random.default_rng([_PUSH_SALT, int(seed) % 2**63])
    step = int(rng.integers(PUSH_STEPS[0], PUSH_STEPS[1]))
    ang = float(rng.uniform(0.0, 2.0 * math.pi))
    return step, float(magnitude) * np.array([math.cos(ang), math.sin(ang)])


class ShiftedWorld:
    """Applies one Shift (or none) to a gym-pusht env: at construction, at reset, around each step,
    and to each wire observation. One per PushTTask; state is per episode (``on_reset``)."""

    def __init__(self, shift: Shift | None) -> None:
        self.shift = shift
        self.events: list[dict[str, Any]] = []  # what happened this episode (e.g. the push), JSON-safe
        self._rng: np.random.Generator | None = None
        self._push: tuple[int, np.ndarray] | None = None
        self._delayed: deque[dict[str, Any]] | None = None

    def env_kwargs(self) -> dict[str, Any]:
        return self.shift.env_kwargs() if self.shift is not None else {}

    def on_make(self, env: Any) -> None:
        """Once, on the unwrapped env before its first reset: block_scale replaces the T's builder."""
        if self.shift is not None and self.shift.kind == "block_scale":
            import functools

            # The env calls self.add_tee(space, pos, angle) in every _setup (each reset); an instance
            # attribute shadows the static method for this env only.
            env.add_tee = functools.partial(type(env).add_tee, scale=TEE_SCALE * float(self.shift.value))

    def on_reset(self, seed: int) -> None:
        """Per episode: the seeded streams (push step and direction, noise) and an empty delay line."""
        self.events = []
        kind = None if self.shift is None else self.shift.kind
        self._push = push_schedule(seed, float(self.shift.value)) if kind == "push" else None  # type: ignore[union-attr,arg-type]
        self._rng = np.random.default_rng([_NOISE_SALT, int(seed) % 2**63]) if kind == "obs_noise" else None
        self._delayed = deque(maxlen=int(self.shift.value) + 1) if kind == "obs_delay" else None  # type: ignore[union-attr,arg-type]

    def before_step(self, env: Any, step: int) -> None:
        """Before the env step with 0-based index ``step``: install the shove when it is due."""
        if self._push is None or step != self._push[0]:
            return
        import pymunk

        dv = (float(self._push[1][0]), float(self._push[1][1]))

        # The velocity is added after each substep's own update (damping, then contacts), so the
        # shove acts for the whole control step and even the quasi-static world carries it.
        def shove(body: Any, gravity: Any, damping: float, dt: float) -> None:
            pymunk.Body.update_velocity(body, gravity, damping, dt)
            body.velocity = (body.velocity[0] + dv[0], body.velocity[1] + dv[1])

        env.block.velocity_func = shove
        self.events.append({"kind": "push", "step": int(step), "velocity": [dv[0], dv[1]]})

    def after_step(self, env: Any, step: int) -> None:
        """After the env step ``step``: the shove lasts one control step."""
        if self._push is not None and step == self._push[0]:
            import pymunk

            env.block.velocity_func = pymunk.Body.update_velocity  # back to the C default

    def observe(self, obs: dict[str, Any]) -> dict[str, Any]:
        """The wire observation the policy receives instead of the true one."""
        if self._rng is not None:
            sigma = float(self.shift.value)  # type: ignore[union-attr,arg-type]
            out = dict(obs)
            for key in NOISY_KEYS:
                if key in out:
                    x = np.asarray(out[key], dtype=np.float64)
                    out[key] = x + self._rng.normal(0.0, sigma, size=x.shape)
            if "sim_state" in out:
                s = np.array(out["sim_state"], dtype=np.float64)
                s[:4] += self._rng.normal(0.0, sigma, size=4)
                out["sim_state"] = s
            return out
        if self._delayed is not None:
            self._delayed.append(obs)
            return dict(self._delayed[0])  # a copy: a caller adding keys must not edit the delay line
        return obs


__all__ = ["DEFAULT_PUSH", "KINDS", "PUSH_STEPS", "SHIFT_TASKS", "Shift", "ShiftedWorld", "as_shift",
           "check_task", "parse_shifts", "push_schedule", "shift_help"]
