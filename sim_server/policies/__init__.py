"""Policies the policy server can serve, and `make_policy(spec)`, the registry that builds them.

Spec: ``BASE[+FAULT[:KEY=VALUE]...]...`` (fault grammar in `faults.py`), where BASE is

- a registered name: ``sine``, ``hold`` (scripted test policies, `base.py`), ``pusht-expert``,
  ``aloha-expert`` (scripted experts, imported lazily so a missing module breaks only its own name);
- a local folder saved by LeRobot's ``save_pretrained`` (ACT, Diffusion, VQ-BeT, ...);
- ``package.module:ClassName``: your own ChunkPolicy class, constructed with the keyword options;
- otherwise an ``owner/name`` Hub id, handed to LeRobot (needs the network or the HF cache).

Heavy imports (torch, lerobot, pymunk) happen only when the matching policy is built.
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
from collections.abc import Sequence
from typing import Any

from safecontract.sim_server.policies.base import ChunkPolicy, HoldPolicy, SinePolicy

__all__ = ["POLICY_REGISTRY", "ChunkPolicy", "HoldPolicy", "SinePolicy", "make_policy", "policy_names",
           "split_policy_spec"]

# name -> "module:Class". Values are import paths so unfinished modules never break other names.
POLICY_REGISTRY: dict[str, str] = {
    "sine": "safecontract.sim_server.policies.base:SinePolicy",
    "hold": "safecontract.sim_server.policies.base:HoldPolicy",
    "pusht-expert": "safecontract.sim_server.policies.pusht_expert:PushTExpert",
    "aloha-expert": "safecontract.sim_server.policies.aloha_expert:AlohaExpert",
}

_IMPORT_PATH_RE = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")
_HUB_ID_RE = re.compile(r"[\w.-]+/[\w.-]+")

# Generic option names -> the constructor parameter names policies actually use.
_ALIASES = {"horizon": ("horizon", "action_horizon"), "action_horizon": ("action_horizon", "horizon")}
# Context options callers pass to every policy (the sim task's name): a policy that does not take
# them is task-agnostic (sine, a LeRobot checkpoint), so they are dropped instead of refused.
_SOFT_OPTIONS = frozenset({"task"})


def policy_names() -> list[str]:
    """Registered base policy names."""
    return list(POLICY_REGISTRY)


def split_policy_spec(spec: str) -> tuple[str, str]:
    """Split ``BASE+FAULTS`` into (base, fault text). The longest '+'-prefix that is a registered
    name or an existing path is the base, so paths containing '+' still work."""
    spec = spec.strip()
    if not spec:
        raise ValueError("empty policy spec")
    parts = spec.split("+")
    for i in range(len(parts), 0, -1):
        head = "+".join(parts[:i])
        if head in POLICY_REGISTRY or os.path.exists(os.path.expanduser(head)):
            return head, "+".join(parts[i:])
    return parts[0], "+".join(parts[1:])


def _import(path: str) -> Any:
    module, _, attr = path.partition(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and module.startswith(exc.name):
            raise ValueError(f"policy module {module!r} is not available: {exc}") from exc
        raise
    try:
        return getattr(mod, attr)
    except AttributeError:
        raise ValueError(f"{module!r} has no attribute {attr!r}") from None


def _construct(factory: Any, name: str, kwargs: dict[str, Any]) -> Any:
    """Call `factory` with the options it accepts, mapping generic names (horizon) to its own."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return factory(**kwargs)
    accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    call: dict[str, Any] = {}
    for key, value in kwargs.items():
        target = next((alt for alt in _ALIASES.get(key, (key,)) if alt in params), None)
        if target is None and accepts_any:
            target = key
        if target is None and key in _SOFT_OPTIONS:
            continue
        if target is None:
            accepted = [p for p in params if p != "self" and params[p].kind is not inspect.Parameter.VAR_POSITIONAL]
            raise ValueError(f"policy {name!r} does not take option {key!r} (it takes {accepted})")
        call[target] = value
    return factory(**call)


def make_policy(spec: str, *, faults: str | Sequence[str] | None = None, seed: int | None = None,
                executed_steps: int | None = None, **kwargs: Any) -> ChunkPolicy:
    """Build a ChunkPolicy from a spec (see module doc).

    faults: extra fault list appended after any inline ``+fault`` items.
    seed: passed to the base constructor when it takes one, seeds the fault profiles, and the
        returned policy is reset with it (so the first episode is deterministic).
    executed_steps: K steps of each chunk the robot executes (fault state carries from step K-1).
    kwargs: constructor options of the base policy (None values are dropped), e.g. horizon,
        task, action_dim, device; `horizon` also reaches policies whose parameter is
        `action_horizon`. An option the policy does not take raises ValueError, except `task`,
        which is dropped for policies that take none (they are task-agnostic).
    """
    base_spec, inline = split_policy_spec(spec)
    options = {k: v for k, v in kwargs.items() if v is not None}
    if seed is not None:
        options_with_seed = dict(options, seed=seed)
    else:
        options_with_seed = options

    if base_spec in POLICY_REGISTRY:
        factory = _import(POLICY_REGISTRY[base_spec])
        policy = _construct_with_optional_seed(factory, base_spec, options, options_with_seed)
    elif os.path.isdir(os.path.expanduser(base_spec)) or _HUB_ID_RE.fullmatch(base_spec):
        from safecontract.sim_server.policies.lerobot_policy import LeRobotPolicy

        policy = _construct(LeRobotPolicy, base_spec, {"path_or_id": base_spec, **options_with_seed})
    elif _IMPORT_PATH_RE.fullmatch(base_spec):
        factory = _import(base_spec)
        policy = _construct_with_optional_seed(factory, base_spec, options, options_with_seed)
    else:
        raise ValueError(
            f"unknown policy {base_spec!r}: use one of {policy_names()}, a LeRobot checkpoint folder, "
            "a Hub id owner/name, or package.module:Class"
        )
    if not isinstance(policy, ChunkPolicy):
        raise ValueError(f"{base_spec!r} did not build a ChunkPolicy (needs metadata, reset, infer)")

    fault_items: list[str] = [inline] if inline else []
    if faults:
        fault_items += [faults] if isinstance(faults, str) else list(faults)
    if fault_items:
        from safecontract.sim_server.policies.faults import FaultedPolicy

        policy = FaultedPolicy(policy, fault_items, seed=seed or 0, executed_steps=executed_steps)
    elif executed_steps is not None and executed_steps < 1:
        raise ValueError("executed_steps must be >= 1")
    if seed is not None:
        policy.reset(seed)
    return policy


def _construct_with_optional_seed(factory: Any, name: str, options: dict[str, Any],
                                  options_with_seed: dict[str, Any]) -> Any:
    """Pass `seed` only to constructors that take it (reset(seed) covers the others)."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        params = {}
    if "seed" in params and "seed" not in options:
        return _construct(factory, name, options_with_seed)
    return _construct(factory, name, options)
