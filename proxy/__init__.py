"""The guard core: contracts, enforcement, calibration, monitors, change detection, monitor selection.

Pure numpy/scipy: no I/O (beyond explicit JSON helpers on Contract), no asyncio, no torch, no rerun.

    from safecontract.proxy import Contract, SafetyGuard, calibrate, select_monitors

Names are resolved lazily (PEP 562), so importing one submodule never drags in the others.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    # contract.py
    "Contract": "contract.model",
    "SCHEMA_VERSION": "contract.model",
    "SoftTier": "contract.model",
    "AlarmCalibration": "contract.model",
    "ContractUpgradeWarning": "contract.model",
    # enforce.py
    "Enforcer": "enforcement.enforcer",
    "EnforceResult": "enforcement.enforcer",
    "Violation": "enforcement.enforcer",
    "KINDS": "enforcement.enforcer",
    "NoSafeActionError": "enforcement.enforcer",
    "Mode": "enforcement.modes",
    "mode_names": "enforcement.modes",
    "register_mode": "enforcement.modes",
    # calibrate.py
    "calibrate": "contract.calibrate",
    "CalibrationReport": "contract.calibrate",
    "ConformalScorer": "contract.calibrate",
    # monitors.py
    "MonitorConfig": "monitors.action_stream",
    "StreamingMonitors": "monitors.action_stream",
    "episode_metrics": "monitors.action_stream",
    # detect.py
    "BernoulliCUSUM": "alarm.cusum",
    "PaperCUSUM": "alarm.cusum",
    # select.py
    "select_monitors": "selection.ranking",
    # guard.py
    "SafetyGuard": "guard",
    "ChunkReport": "guard",
    "DetectorConfig": "guard",
    "calibrate_contract": "guard",
}

__all__ = list(_EXPORTS)  # built from the table above


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'safecontract.proxy' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"safecontract.proxy.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
