"""Which contract a new robot session gets: a stored name (its latest version) or a file."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from safecontract.proxy.contract import Contract

log = logging.getLogger("safecontract.proxy")


class ContractSource:
    """Resolves the contract of a new connection from ``--contract NAME_OR_FILE`` (or none)."""

    def __init__(self, spec: str | None, store: Any) -> None:
        self.spec = spec
        self._store = store
        self._file_contract: Contract | None = None
        self.kind = "none"
        self.pending = False  # a stored-contract name that did not exist at start-up
        if spec is None:
            return
        record = store.get_contract(spec)
        if record is not None:
            Contract.from_dict(record.body)  # fail at startup, not at the first robot
            self.kind = "store"
            return
        path = Path(spec).expanduser()
        if path.is_file():
            self._file_contract = Contract.load(path)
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

        Raises LookupError when the stored contract is missing (the robot is refused).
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
        return Contract.from_dict(record.body), record.name, record.version
