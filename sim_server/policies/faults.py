"""Synthetic fault profiles: seeded transformations of any ChunkPolicy's chunks.

Each profile imitates the *signature* of a failure seen in real learned policies (jumpy discrete
actions, sluggish/stuck motion, stale open-loop chunks, ...). They are synthetic profiles for
testing monitors and the guard; none of them is, or claims to be, a model of a real architecture.

Spec grammar (command line `--fault LIST`, or inline after a policy: `pusht-expert+quantize+stall`)::

    LIST   := FAULT (("+" | ",") FAULT)*
    FAULT  := NAME (":" KEY "=" VALUE)*         e.g. noise:sigma=25   stall:p=0.05:steps=30
    a bare `KEY=VALUE` item after "," adds a parameter to the fault before it, so
    `spike:p=0.02,mag=40,stall` is spike(p=0.02, mag=40) followed by stall (fault names never
    contain "=", so the list is unambiguous).

Faults apply left to right. Magnitudes are in env units (`sigma`, `mag`, `step`); when not given,
they default to a fraction of the per-joint action range `scale = action_high - action_low` from the
policy's metadata (or, without those keys, the per-joint peak-to-peak of the first chunk after a
reset; a zero range falls back to `max(0.1 * |value|, 1)`).

Faults (name: signature; parameters with their defaults):

* `quantize`: snaps each joint to a uniform grid codebook anchored at action_low (or 0): staircase
  motion, jumps of one grid step like a discrete-token action head. step (None), step_rel (0.125).
* `lag`: first-order low-pass y += alpha (x - y), carried across chunks: smooth but sluggish. alpha (0.15).
* `stall`: freezes: each step starts a freeze of `steps` steps with probability p; afterwards the output
  catches up no faster than `speed` x the base's own fastest step, so there is no jump: smooth but
  stuck. p (0.03), steps (25), speed (1.0).
* `chunk`: stale open-loop chunks: only every `every`-th chunk is fresh, the others replay it: jumps at
  chunk boundaries. every (3).
* `noise`: i.i.d. Gaussian noise per step and joint; with `spread` > 0 each episode's sigma is scaled by
  a factor drawn from U(1 - spread, 1 + spread) at reset (severity varies between episodes).
  sigma (None), sigma_rel (0.03), spread (0).
* `spike`: rare large jumps: with probability p per step one random joint jumps by +-mag for `width`
  steps. p (0.01), mag (None), mag_rel (0.5), width (1).
* `nan`: rare non-finite bursts: with probability p per step (outside a burst) a burst of `length`
  steps starts; value nan / inf / mix, on one random joint or all. p (0.01), length (3), value (nan),
  joints (one).
* `slow`: latency: sleeps ms + U(0, jitter_ms) per chunk. ms (200), jitter_ms (0).
* `drop`: disconnect: the chunk after `after` served chunks (counted since reset) raises
  PolicyDisconnect, which the server turns into a close 1011 (mode=close) or a TCP abort
  (mode=abort); the count then restarts. after (20), mode (close).

Determinism: `reset(seed)` reseeds every fault from `(seed, position, name)`; `reset(None)` uses
the wrapper's `seed`. Stateful faults carry their state from the last *executed* step of a chunk
(`executed_steps`, default the whole chunk), matching an ActionChunkBroker executing K steps.

The fault kinds themselves (and how to add one) are in ``fault_kinds.py``; this module parses specs
and wraps a policy.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safecontract.sim_server.policies.base import ChunkPolicy, as_chunk
from safecontract.sim_server.policies.fault_kinds import FAULTS, Fault, FaultContext

__all__ = [
    "FAULTS",
    "Fault",
    "FaultSpec",
    "FaultedPolicy",
    "apply_faults",
    "format_fault_specs",
    "parse_fault_specs",
]


@dataclass(frozen=True)
class FaultSpec:
    """A parsed fault: its name and the parameters given explicitly (strings become typed later)."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        return self.name + "".join(f":{k}={v}" for k, v in self.params.items())


def parse_fault_specs(text: str | Sequence[str] | None) -> list[FaultSpec]:
    """Parse a fault list (grammar in the module docstring). Validates names and parameters."""
    if text is None:
        return []
    if not isinstance(text, str):
        return [spec for item in text for spec in parse_fault_specs(item)]
    specs: list[FaultSpec] = []
    for token in text.replace("+", ",").split(","):
        token = token.strip()
        if not token:
            continue
        parts = [p.strip() for p in token.split(":")]
        head = parts[0]
        if "=" in head:
            if not specs:
                raise ValueError(f"fault parameter {head!r} comes before any fault name")
            target = specs[-1]  # every part is a parameter of the previous fault
        else:
            if head not in FAULTS:
                raise ValueError(f"unknown fault {head!r}; known faults: {', '.join(FAULTS)}")
            target = FaultSpec(head, {})
            specs.append(target)
            parts = parts[1:]
        for part in parts:
            key, sep, value = part.partition("=")
            if not sep or not key.strip():
                raise ValueError(f"fault {target.name!r}: expected KEY=VALUE, got {part!r}")
            target.params[key.strip()] = value.strip()
    for spec in specs:
        FAULTS[spec.name](**spec.params)  # validate now, with a clear message
    return specs


def format_fault_specs(specs: Sequence[FaultSpec]) -> str:
    """Canonical text of a fault list, e.g. 'noise:sigma=25+stall'."""
    return "+".join(str(s) for s in specs)


class FaultedPolicy:
    """A ChunkPolicy wrapped by synthetic fault profiles (applied left to right).

    metadata: the base metadata with `policy` = "BASE+FAULTS", plus `base_policy`, `faults`
    (list of {"name", "params"}) and `synthetic_faults` (a reminder string).
    """

    def __init__(self, base: ChunkPolicy, faults: str | Sequence[str] | Sequence[FaultSpec], *,
                 seed: int = 0, executed_steps: int | None = None) -> None:
        if isinstance(faults, str) or (faults and not isinstance(faults[0], FaultSpec)):
            specs = parse_fault_specs(faults)  # type: ignore[arg-type]
        else:
            specs = list(faults)  # type: ignore[arg-type]
        if executed_steps is not None and executed_steps < 1:
            raise ValueError("executed_steps must be >= 1")
        self.base = base
        self.specs = specs
        self.faults = [FAULTS[s.name](**s.params) for s in specs]
        self.seed = int(seed)
        self.executed_steps = executed_steps
        base_meta = dict(base.metadata)
        self.horizon = int(base_meta["action_horizon"])
        self.dim = int(base_meta["action_dim"])
        self.metadata = {
            **base_meta,
            "policy": f"{base_meta['policy']}+{format_fault_specs(specs)}" if specs else base_meta["policy"],
            "base_policy": base_meta["policy"],
            "faults": [{"name": f.NAME, "params": dict(f.params)} for f in self.faults],
            "synthetic_faults": "synthetic fault profiles for testing, not models of real architectures",
        }
        self._reset_faults(self.seed)

    def _reset_faults(self, seed: int) -> None:
        self._ctx = FaultContext(self.base.metadata, self.executed_steps)
        for i, fault in enumerate(self.faults):
            fault.reset(np.random.default_rng([seed, i, zlib.crc32(fault.NAME.encode())]))

    def reset(self, seed: int | None = None) -> None:
        """Reset the base policy and reseed every fault (None: the wrapper's seed)."""
        self.base.reset(seed)
        self._reset_faults(self.seed if seed is None else int(seed))

    def infer(self, obs: dict) -> np.ndarray:
        raw = as_chunk(self.base.infer(obs), self.horizon, self.dim)
        return apply_faults(self.faults, raw, self._ctx)


def apply_faults(faults: Sequence[Fault], chunk: np.ndarray, ctx: FaultContext) -> np.ndarray:
    """Apply `faults` in order to an (H, D) chunk; the result keeps the chunk's float dtype."""
    work = np.array(chunk, dtype=np.float64)
    ctx.resolve(work)
    with np.errstate(invalid="ignore", over="ignore"):
        for fault in faults:
            work = fault.apply(work, ctx)
    return work.astype(chunk.dtype, copy=False)
