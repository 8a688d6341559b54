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
    "Contract": "contract",
    "SCHEMA_VERSION": "contract",
    "SoftTier": "contract",
    "AlarmCalibration": "contract",
    "ContractUpgradeWarning": "contract",
    # enforce.py
    "Enforcer": "enforce",
    "EnforceResult": "enforce",
    "Violation": "enforce",
    "MODES": "enforce",
    "KINDS": "enforce",
    "NoSafeActionError": "enforce",
    # calibrate.py
    "calibrate": "calibrate",
    "CalibrationReport": "calibrate",
    "ConformalScorer": "calibrate",
    # monitors.py
    "MonitorConfig": "monitors",
    "StreamingMonitors": "monitors",
    "episode_metrics": "monitors",
    # detect.py
    "BernoulliCUSUM": "detect",
    "PaperCUSUM": "detect",
    # select.py
    "select_monitors": "select",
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
