"""The experiment's demonstrations and its contract, calibrated through a proxy's REST endpoint.

``ensure_demos`` records the task expert's demos in-process once (``DIR/demos/demos.npz``, seeds from
``seed + DEMO_SEED_OFFSET``, disjoint from the evaluation seeds). ``calibrate_via_proxy`` stores the
contract ``POST /v1/contracts/experiment/calibrate`` returns, with the task's hard envelope and
``state_key`` from its robot profile and the experiment's ``alpha`` (soft tier) and ``beta`` (alarm
budget over episodes), in the experiment's proxy database (``lab/demos.calibration_payload``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.lab.experiment.config import (
    CONTRACT_NAME,
    DEMO_SEED_OFFSET,
    ExperimentConfig,
    ExperimentError,
    write_json,
)

log = logging.getLogger(__name__)


def envelope_for(task: str) -> tuple[list[float], list[float], list[str]]:
    """(lower, upper, joint names): the hard envelope a calibrated contract may never exceed."""
    from safecontract.clients.robot_profile import robot_profile_for

    prof = robot_profile_for(task)
    return [float(x) for x in prof["lower"]], [float(x) for x in prof["upper"]], list(prof["joint_names"])


def ensure_demos(cfg: ExperimentConfig, out: Path) -> list[np.ndarray]:
    """The expert demos of DIR/demos/demos.npz, recorded first if absent.

    Demos run to the task's own time limit (``max_steps`` of ``task_kwargs`` is an evaluation cap, not
    a property of the expert): a calibration set of complete, successful expert episodes.
    """
    from safecontract.lab.demos import load_demos, min_alarm_episodes, record_demos

    path = out / "demos" / "demos.npz"
    if path.exists():
        return load_demos(path)
    demo_kw = {k: v for k, v in cfg.task_kwargs.items() if k != "max_steps"}
    summary = record_demos(cfg.task, cfg.demos, cfg.seed + DEMO_SEED_OFFSET, path, workers=min(cfg.workers, cfg.demos),
                           task_kw=demo_kw, progress=cfg.progress)
    write_json(out / "demos" / "summary.json", {"attempted": summary.attempted, "kept": summary.kept,
                                                "successes": summary.successes, "frames": summary.frames,
                                                "seed": cfg.seed + DEMO_SEED_OFFSET, "records": summary.records})
    if summary.kept < 2:
        raise ExperimentError(f"only {summary.kept} of {summary.attempted} expert demos succeeded; "
                              "calibration needs at least 2 (raise --demos)")
    if summary.kept < min_alarm_episodes(cfg.beta):
        log.warning("%d demos kept: fewer than the %d episodes the alarm guarantee at beta=%g needs "
                    "(raise --demos)", summary.kept, min_alarm_episodes(cfg.beta), cfg.beta)
    return load_demos(path)


def contract_core(body: dict[str, Any]) -> dict[str, Any]:
    """The parts of a contract body that decide enforcement and alarms (volatile provenance left out)."""
    keys = ("lower", "upper", "max_delta", "max_accel", "max_jerk", "joint_names", "name", "soft", "state_key",
            "alarm")
    core = {k: body.get(k) for k in keys}
    core["conformal"] = (body.get("metadata") or {}).get("conformal")
    return core


def calibrate_via_proxy(cfg: ExperimentConfig, out: Path, demos: Sequence[np.ndarray], db: Path,
                        token: str) -> dict[str, Any]:
    """Store the contract in the experiment's proxy database through a proxy's REST API.

    A short-lived monitor-only proxy on the experiment's database does it, before the condition proxies
    start, so those find the contract stored when they come up. On resume the stored contract is reused
    if it is the one in DIR/contract.json; a re-calibration that gives another contract is an error
    (the finished episodes ran under the old one).
    """
    from safecontract.lab.demos import calibration_payload
    from safecontract.lab.stack import LocalStack, ProxySpec, StackError
    from safecontract.wire import msgpack_numpy as wire

    saved_path = out / "contract.json"
    saved = json.loads(saved_path.read_text()) if saved_path.exists() else None
    # The calibration proxy never connects upstream (no robot connects to it): any address will do.
    with LocalStack(out / "stack" / "calibrate", upstream="ws://127.0.0.1:9", db_path=db, token=token,
                    proxies={"calibrate": ProxySpec(mode="monitor")}) as stack:
        stored: dict[str, Any] | None = None
        try:
            stored = stack.request("calibrate", "GET", f"/v1/contracts/{CONTRACT_NAME}")
        except StackError as exc:
            if "HTTP 404" not in str(exc):
                raise
        if stored is not None and saved is not None:
            body = stored.get("contract", stored)
            if contract_core(body) == contract_core(saved):
                return saved
        payload = calibration_payload(cfg.task, demos, alpha=cfg.alpha, beta=cfg.beta, seed=cfg.seed)
        answer = stack.request("calibrate", "POST", f"/v1/contracts/{CONTRACT_NAME}/calibrate",
                               wire.packb(payload), content_type="application/msgpack")
    contract = answer["contract"]
    if saved is not None and contract_core(saved) != contract_core(contract):
        raise ExperimentError(f"{out}: re-calibrating from the cached demos gave another contract than the "
                              "one the finished episodes ran under (contract.json); use another --out folder")
    write_json(saved_path, contract)
    write_json(out / "calibration.json", {"version": answer.get("version"), "report": answer.get("report"),
                                          "table": answer.get("table")})
    return contract


__all__ = ["calibrate_via_proxy", "contract_core", "ensure_demos", "envelope_for"]
