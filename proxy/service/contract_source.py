"""Which contract a new robot session gets (a stored name's latest version, or a file), and the one
loader that turns a contract body into what a session runs (``load_guard``).

``PUT /v1/contracts/{name}`` and ``calibrate`` validate with ``load_guard`` before they store, and
a session is built with it, so a stored contract is one a robot session can load (its ``metadata["samples"]``
too: ``contract_samples``). Should a stored
one still fail (a contract written by another version, or straight into the database), the robot
is refused with 503 ("contract unusable"), never an HTTP 500.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.guard import SafetyGuard
from safecontract.proxy.service.config import check_samples

log = logging.getLogger("safecontract.proxy")


class ContractUnusable(ValueError):
    """A stored contract that this proxy cannot load (the robot is refused with 503)."""


def load_guard(contract: Contract | Mapping[str, Any] | None, *, mode: str,
               exec_steps: int | None, samples: int = 1) -> tuple[Contract | None, SafetyGuard]:
    """(contract, guard) exactly as a robot session builds them; None = monitor-only.

    samples: the proxy's ``--samples`` N; the contract's ``metadata["samples"]`` wins (``guard.samples``).

    contract: a Contract or its stored dict (``Contract.to_dict()``). Raises ValueError or
    TypeError (message says what is wrong) if it cannot be loaded or guarded in ``mode``.
    """
    if contract is not None and not isinstance(contract, Contract):
        contract = Contract.from_dict(contract)
    n = contract_samples(contract) or samples
    return contract, SafetyGuard(contract, mode if contract is not None else "monitor", executed_steps=exec_steps,
                                 samples=n)


def contract_samples(contract: Contract | None) -> int | None:
    """The contract's ``metadata["samples"]`` (sample dispersion's N, samples.py), None when it names none.
    Raises ValueError for a value outside 1..MAX_SAMPLES (PUT and calibrate refuse such a contract)."""
    if contract is None or "samples" not in contract.metadata:
        return None
    return check_samples(contract.metadata["samples"], "contract metadata.samples")


class ContractSource:
    """Resolves the contract of a new connection from ``--contract NAME_OR_FILE`` (or none)."""

    def __init__(self, spec: str | None, store: Any, *, mode: str = "clip", exec_steps: int | None = None) -> None:
        self.spec = spec
        self._store = store
        self._file_contract: Contract | None = None
        self.kind = "none"
        self.pending = False  # a stored-contract name that did not exist at start-up
        if spec is None:
            return
        record = store.get_contract(spec)
        if record is not None:
            load_guard(record.body, mode=mode, exec_steps=exec_steps)  # fail at startup, not at the first robot
            self.kind = "store"
            return
        path = Path(spec).expanduser()
        if path.is_file():
            self._file_contract = Contract.load(path)
            load_guard(self._file_contract, mode=mode, exec_steps=exec_steps)
            self.kind = "file"
            return
        if path.suffix == ".json" or "/" in spec or "\\" in spec:
            raise ValueError(f"--contract {spec!r}: no such contract file")
        # A name that is not stored yet: robots are refused (503) until someone stores it with
        # PUT /v1/contracts/NAME or POST /v1/contracts/NAME/calibrate. Never unbounded meanwhile.
        self.kind = "store"
        self.pending = True
        log.warning(
            "contract %r is not in the store yet: robot connections are refused until it is stored "
            "(PUT /v1/contracts/%s or POST /v1/contracts/%s/calibrate)", spec, spec, spec,
        )

    def resolve(self) -> tuple[Contract | None, str | None, int | None]:
        """(contract, name, version) for a new session; (None, None, None) in monitor-only mode.

        Raises LookupError when the stored contract is missing, ContractUnusable when it cannot be
        loaded (the robot is refused either way).
        """
        if self.kind == "none":
            return None, None, None
        if self.kind == "file":
            assert self._file_contract is not None
            return self._file_contract, self._file_contract.name, None
        record = self._store.get_contract(self.spec)
        if record is None:
            if self.pending:
                raise LookupError(f"contract {self.spec!r} has not been stored yet (calibrate or PUT it first)")
            raise LookupError(f"contract {self.spec!r} is no longer in the store")
        try:
            contract = Contract.from_dict(record.body)
        except Exception as exc:  # any failure of a stored body is "unusable", never a crash
            raise ContractUnusable(f"stored contract {record.name!r} version {record.version} cannot be loaded: "
                                   f"{type(exc).__name__}: {exc}") from exc
        return contract, record.name, record.version
