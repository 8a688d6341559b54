"""Calibration as the guard needs it: ``calibrate()`` plus monitor thresholds, and alarm replays.

``calibrate_contract`` is what ``POST /v1/contracts/{name}/calibrate`` and ``safecontract calibrate``
call. Importable as ``safecontract.proxy.guard.calibrate_contract`` too.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from safecontract.proxy.contract.calibrate import calibrate
from safecontract.proxy.contract.calibration_report import CalibrationReport
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.monitors.config import MonitorConfig

__all__ = ["calibrate_contract", "holdout_false_alarms", "monitor_config_from_demos"]


def monitor_config_from_demos(episodes: Sequence[np.ndarray], contract: Contract) -> MonitorConfig:
    """Monitor thresholds derived from demonstrations, in the demos' own units.

    - velocity: the contract's per-joint SOFT velocity limit (what a demonstration rarely exceeds;
      the hard limit is what it never reaches, so counting against it would show nothing);
    - jerk limit: the 99.9th percentile of the per-step L∞ third difference over the demos
      (the paper hand-picked 50 px for PushT and 0.5 for ALOHA);
    - stall threshold: a quarter of the median per-step L2 movement of the demos (the paper
      hand-picked 2 px and 0.01 rad).
    """
    jerks: list[np.ndarray] = []
    moves: list[np.ndarray] = []
    for ep in episodes:
        a = np.asarray(ep, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] < 2:
            continue
        d = np.diff(a, axis=0)
        moves.append(np.linalg.norm(d, axis=1))
        if a.shape[0] >= 4:
            jerks.append(np.abs(np.diff(a, n=3, axis=0)).max(axis=1))
    overrides: dict[str, Any] = {"name": contract.name}
    if jerks:
        jerk_limit = float(np.percentile(np.concatenate(jerks), 99.9))
        if jerk_limit > 0:
            overrides["jerk_limit"] = jerk_limit
    move = np.concatenate(moves) if moves else np.zeros(0)
    move = move[move > 0]
    if move.size:
        overrides["stall_threshold"] = float(0.25 * np.median(move))
    return MonitorConfig.from_max_delta(contract.soft_limits.max_delta, **overrides)


def calibrate_contract(
    episodes: Sequence[np.ndarray], **calibrate_kwargs: Any
) -> tuple[Contract, CalibrationReport]:
    """`calibrate()` (same keywords: alpha, beta, state_key, envelope, ...) plus the monitor
    thresholds derived from the same demos, and the guard's alarm replayed on the holdout demos.

    The thresholds go into `contract.metadata["monitors"]` (a MonitorConfig dict), so a guard built
    later from the stored contract alone monitors with the same settings.
    """
    contract, report = calibrate(episodes, **calibrate_kwargs)
    config = monitor_config_from_demos(episodes, contract)
    metadata = dict(contract.metadata)
    metadata["monitors"] = config.to_dict()
    contract = dataclasses.replace(contract, metadata=metadata)
    report.detector_holdout = holdout_false_alarms(contract, [episodes[i] for i in report.holdout_episodes])
    return contract, report


def holdout_false_alarms(contract: Contract, episodes: Sequence[np.ndarray], chunk: int = 10) -> dict[str, Any] | None:
    """The guard's alarm replayed on (successful, in-distribution) episodes, chunk by chunk: how many alarm.

    With the episode-calibrated alarm this is a check of its guarantee (the holdout demos' maxima
    are part of its calibration, so expect about β); with the per-frame computed-ARL detector it
    is usually far above what the ARL promises, because consecutive actions are not independent.
    None when there are no episodes or the guard has nothing to alarm on.
    """
    from safecontract.proxy.guard import SafetyGuard  # guard imports this module

    if not episodes:
        return None
    guard = SafetyGuard(contract, "monitor")
    if guard.scorer is None and contract.alarm is None:
        return None
    alarmed = 0
    for ep in episodes:
        guard.reset()
        a = np.asarray(ep, dtype=np.float64)
        fired = False
        for start in range(0, a.shape[0], chunk):
            fired |= guard.step(a[start:start + chunk])[1].alarm
        alarmed += int(fired)
    return {"episodes": len(episodes), "alarmed": alarmed, "rate": alarmed / len(episodes)}
