"""What the policy server serves per URL path, and how it reads an observation's episode keys.

``Route``: one served policy (its metadata frame, and the policy instance a new connection gets:
the shared one, or a fresh one from a factory). ``parse_seed`` / ``is_true`` read the optional
``"seed"`` / ``"reset"`` keys of an observation (DESIGN.md "Policy servers"); ``RequestError``
carries a message that is safe to send to the client. Used by ``sim_server/policy_server.py``.
"""

from __future__ import annotations

import asyncio
import urllib.parse
from collections.abc import Callable
from typing import Any

import numpy as np

from safecontract.sim_server.policies.base import ChunkPolicy
from safecontract.wire.msgpack_numpy import packb


class RequestError(Exception):
    """An error whose text is safe to send to the client."""


def parse_seed(value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    if isinstance(value, np.integer):
        value = int(value)
    if type(value) is not int or value < 0:
        raise RequestError("bad observation: 'seed' must be a non-negative int")
    return value


def is_true(value: Any) -> bool:
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind == "b":
        return bool(value)
    return value is True or (isinstance(value, np.bool_) and bool(value))


PolicySource = ChunkPolicy | Callable[[], ChunkPolicy]
"""A policy instance (shared by every connection, calls serialised) or a zero-argument factory
(one fresh instance per connection: the right choice for stateful policies and concurrent robots)."""


class Route:
    """One served policy: its metadata frame and where connections get their policy from."""

    def __init__(self, path: str, source: PolicySource, metadata_extra: dict | None) -> None:
        if isinstance(source, ChunkPolicy) and not isinstance(source, type):
            self.shared: ChunkPolicy | None = source
            self.factory: Callable[[], ChunkPolicy] | None = None
            probe = source
        elif callable(source):
            self.shared, self.factory = None, source
            probe = source()  # one instance up front: validates the spec and gives the metadata
            if not isinstance(probe, ChunkPolicy):
                raise ValueError(f"policy factory for {path!r} did not return a ChunkPolicy")
        else:
            raise ValueError(f"policy for {path!r} must be a ChunkPolicy or a factory returning one")
        self.path = path
        self.metadata = {**dict(probe.metadata), **(metadata_extra or {})}
        for key in ("policy", "action_dim", "action_horizon"):
            if key not in self.metadata:
                raise ValueError(f"policy metadata lacks {key!r} (see ChunkPolicy in sim_server/policies/base.py)")
        self.metadata_frame = packb(self.metadata)  # fails early if metadata is not msgpack-safe
        self.horizon = int(self.metadata["action_horizon"])
        self.dim = int(self.metadata["action_dim"])
        self._spare: ChunkPolicy | None = probe if self.factory is not None else None
        self.lock = asyncio.Lock()

    def connection_policy(self) -> tuple[ChunkPolicy, asyncio.Lock]:
        """The policy (and the lock serialising calls into it) for a new connection."""
        if self.shared is not None:
            return self.shared, self.lock
        policy, self._spare = (self._spare, None) if self._spare is not None else (self.factory(), None)
        return policy, asyncio.Lock()


def normalise_path(path: str) -> str:
    path = path.split("?", 1)[0]
    return "/" + urllib.parse.unquote(path).strip("/")
