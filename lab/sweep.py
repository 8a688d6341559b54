"""How alpha and beta move the trust numbers of a finished experiment, by exact replay.

For each (alpha, beta) the experiment's own demos (``DIR/demos/demos.npz``) are calibrated again with
the same envelope, joint names, state key and seed as the experiment's REST calibration (the same
``calibrate_contract`` the endpoint calls), and the recorded raw actions of every ``none`` run (the
proxy in monitor mode) are replayed through a monitor-mode ``SafetyGuard`` built from that contract.

Why this is exact for ``none``: in monitor mode the proxy never changes an action, so the robot's
closed loop, and hence the raw actions it received, do not depend on the contract; the alarm is a
deterministic function of those raw actions. Enforcement does not depend on alpha or beta either:
the hard tier (robot envelope, velocity/acceleration limits from per-episode peaks) is fitted without
them, so ``clip``/``scale`` episodes are the same for every (alpha, beta). The sweep therefore reports
the hard tier once and, per (alpha, beta), the soft tier's holdout touches, the alarm threshold with its
guarantee, false alarms on successful episodes and detection on failed ones, per policy.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["format_sweep", "sweep_experiment"]


def _none_runs(exp_dir: Path, folders: dict[str, str]) -> dict[str, list[tuple[dict[str, Any], dict[str, np.ndarray]]]]:
    from safecontract.clients.runfolder import load_episode, read_index

    runs: dict[str, list[tuple[dict[str, Any], dict[str, np.ndarray]]]] = {}
    for policy, folder in folders.items():
        run = exp_dir / folder / "none"
        records = read_index(run)
        if records:
            runs[policy] = [(rec, load_episode(run, i)) for i, rec in sorted(records.items())]
    return runs


def sweep_experiment(exp_dir: str | Path, alphas: Sequence[float], betas: Sequence[float]) -> dict[str, Any]:
    """Replay the experiment's ``none`` runs under contracts recalibrated at every (alpha, beta).

    Returns ``{"task", "demos", "policies", "rows": [{"alpha", "beta", "threshold", "guarantee",
    "n_episodes", "soft_touch_episodes", "hard_touch_episodes", "per_policy": {policy: replay}}]}``;
    each replay is ``lab.experiment.alarms.replay_alarms``'s dict (false alarms on successes and
    detection on failures with Wilson CIs, lead times).
    """
    from safecontract.clients.robot_profile import robot_profile_for
    from safecontract.lab.demos import load_demos
    from safecontract.lab.experiment.alarms import replay_alarms
    from safecontract.proxy.guard import calibrate_contract

    exp_dir = Path(exp_dir)
    meta_path = exp_dir / "experiment.json"
    if not meta_path.exists():
        raise ValueError(f"{exp_dir} is not an experiment folder (no experiment.json)")
    meta = json.loads(meta_path.read_text())
    cfg = meta["config"]
    demos = load_demos(exp_dir / "demos" / "demos.npz")
    runs = _none_runs(exp_dir, meta["folders"])
    if not runs:
        raise ValueError(f"{exp_dir} has no finished 'none' runs to replay")
    prof = robot_profile_for(cfg["task"])
    envelope = (np.asarray(prof["lower"], dtype=np.float64), np.asarray(prof["upper"], dtype=np.float64))
    rows: list[dict[str, Any]] = []
    for alpha in alphas:
        for beta in betas:
            contract, report = calibrate_contract(
                demos, alpha=float(alpha), beta=float(beta), seed=int(cfg["seed"]), envelope=envelope,
                joint_names=list(prof["joint_names"]), state_key=prof.get("state_key"), name="sweep")
            rep = report.to_dict()
            touches = rep.get("touches") or {}
            alarm = contract.alarm
            rows.append({
                "alpha": float(alpha), "beta": float(beta),
                "threshold": None if alarm is None else alarm.threshold,
                "guarantee": None if alarm is None else alarm.guarantee,
                "n_episodes": None if alarm is None else alarm.n_episodes,
                "soft_touch_episodes": (touches.get("soft") or {}).get("episodes"),
                "hard_touch_episodes": (touches.get("hard") or {}).get("episodes"),
                "per_policy": {p: replay_alarms(eps, contract.to_dict(), cfg.get("exec_steps"))
                               for p, eps in runs.items()},
            })
    return {"task": cfg["task"], "demos": len(demos), "policies": list(runs), "rows": rows}


def _rate(d: dict[str, Any]) -> str:
    if not d or not d.get("n"):
        return "–"
    return f"{d['k']}/{d['n']}"


def format_sweep(result: dict[str, Any]) -> str:
    """A markdown table: one row per (alpha, beta), per policy false alarms on successes / detection."""
    pols = result["policies"]
    head = ["alpha", "beta", "threshold", "guarantee", "soft-tier touch (episodes)"]
    for p in pols:
        head += [f"{p}: false alarms (successes)", f"{p}: detected (failures)"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in result["rows"]:
        soft = r["soft_touch_episodes"]
        cells = [f"{r['alpha']:g}", f"{r['beta']:g}",
                 "–" if r["threshold"] is None else f"{r['threshold']:.3g}",
                 "–" if r["guarantee"] is None else f"<= {r['guarantee']:.3f}",
                 "–" if soft is None else f"{100 * soft:.0f} %"]
        for p in pols:
            rp = r["per_policy"][p]
            cells += [_rate(rp["false_alarms_on_successes"]), _rate(rp["detection_on_failures"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
