"""The experiment's runs: one LocalStack per policy group, one proxy per condition, the runner per cell.

``run_all`` starts, for each group of policy specs, a policy server (or uses a running one for a
ws:// spec) and one proxy per condition on the experiment's contract database, checks that each
spec's proxy URL reaches that spec (a proxy that does not forward the URL path makes the experiment
fall back to one policy server per spec), and runs every (policy, condition) with the real
openpi-client (``clients/runner.py``, or Ray tasks with ``--ray``), resuming finished episodes.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Any

from safecontract.lab.experiment.config import (
    CALIBRATION_CELL,
    CONDITIONS,
    CONTRACT_NAME,
    SHIFT_CONDITION,
    ExperimentConfig,
    ExperimentError,
    is_url,
    policy_label,
)

log = logging.getLogger(__name__)


def _served_policy(url: str) -> str | None:
    """The ``policy`` a WebSocket endpoint names in its metadata frame (one short connection)."""
    import warnings

    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="connect\\(\\) must be used", category=DeprecationWarning)
        client = WebsocketClientPolicy(url, None)
    try:
        meta = client.get_server_metadata() or {}
        return meta.get("policy") if isinstance(meta, dict) else None
    finally:
        ws = getattr(client, "_ws", None)
        if ws is not None:
            ws.close()


def _plan_groups(cfg: ExperimentConfig) -> list[list[str]]:
    """Which specs share a policy server: URL specs alone; the others together unless per-policy."""
    urls = [[s] for s in cfg.policies if is_url(s)]
    local = [s for s in cfg.policies if not is_url(s)]
    if cfg.layout == "per-policy":
        return [[s] for s in local] + urls
    return ([local] if local else []) + urls


def _proxies(cfg: ExperimentConfig, recordings: Path | None = None, group: int = 0) -> dict[str, Any]:
    """One proxy per condition; with `recordings`, each saves a Rerun recording of its sessions there
    (open one with `rerun FILE.rrd`)."""
    from safecontract.lab.stack import ProxySpec

    def extra(c: str) -> tuple[str, ...]:
        samples = () if cfg.samples == 1 else ("--samples", str(cfg.samples))
        if recordings is None or not cfg.rerun:
            return samples
        recordings.mkdir(parents=True, exist_ok=True)
        return (*samples, "--rerun", "save", str(recordings / f"{c}-group{group}.rrd"))

    return {c: ProxySpec(mode=CONDITIONS[c], contract=CONTRACT_NAME, exec_steps=cfg.exec_steps,
                         extra_args=extra(c)) for c in cfg.conditions}


def _start_stack(cfg: ExperimentConfig, group: list[str], out: Path, db: Path, token: str, n: int) -> Any:
    """A started LocalStack for `group`: its own policy server (or a running one for a URL spec) and one
    proxy per condition, all on the experiment's contract database and token."""
    from safecontract.lab.stack import LocalStack

    run_dir = out / "stack" / f"group{n}"
    proxies = _proxies(cfg, out / "recordings", n)
    if is_url(group[0]):
        stack = LocalStack(run_dir, upstream=group[0], proxies=proxies, db_path=db, token=token)
    else:
        stack = LocalStack(run_dir, policies=group, proxies=proxies, db_path=db, token=token,
                           policy_args=_policy_args(cfg))
    stack.start()
    return stack


def _policy_args(cfg: ExperimentConfig) -> tuple[str, ...]:
    """Extra policy-server options: fault state must carry from the step the robot really executed last,
    and with several workers the policies live in as many processes (the scripted experts plan in
    Python: in the server's threads two robots would share one core)."""
    args = ("--executed-steps", str(cfg.exec_steps)) if cfg.exec_steps else ()
    return args + (("--processes", str(cfg.workers)) if cfg.workers > 1 else ())


def _expected_names(stack: Any, group: list[str]) -> dict[str, str | None]:
    """The metadata ``policy`` name each spec's own route serves (asked directly, no proxy session).

    A LeRobot folder is named by its checkpoint, not by the spec text, so the name is asked, not guessed.
    """
    return {spec: _served_policy(stack.direct_url(None if is_url(spec) else spec)) for spec in group}


def _misrouted(stack: Any, group: list[str], condition: str, expected: dict[str, str | None]) -> list[str]:
    """Specs whose proxy URL reaches another policy (a proxy that does not forward the URL path).

    When two routes serve the same metadata name the check cannot tell them
    apart, and every spec is reported so that the caller falls back to one policy server per spec.
    """
    if len(group) < 2:
        return []
    names = list(expected.values())
    if None in names or len(set(names)) != len(names):
        return [f"{spec}: routes not distinguishable by metadata name {expected[spec]!r}" for spec in group]
    wrong = []
    for spec in group:
        served = _served_policy(stack.robot_url(spec, proxy=condition))
        if served != expected[spec]:
            wrong.append(f"{spec} -> {served}")
    return wrong


def post_missing_outcomes(stack: Any, cond: str, records: list[dict[str, Any]]) -> None:
    """Record the outcomes the runner could not post (``outcome_posted`` false) in the proxy's store.

    The runner posts each outcome itself (``proxy_api`` + ``proxy_token``, a REST bearer token kept
    apart from the robot's WebSocket ``api_key``); this is the fallback for a POST that failed. The
    proxy accepts an outcome for a closed session. ``records``: only the episodes this invocation ran.
    """
    from safecontract.lab.stack import StackError

    for rec in records:
        if rec.get("outcome_posted") or not rec.get("session_id") or rec.get("error"):
            continue
        try:
            outcome = {"success": bool(rec["success"]), "steps": int(rec["steps"]), "coverage": rec.get("coverage")}
            stack.request(cond, "POST", f"/v1/sessions/{rec['session_id']}/outcome", outcome, timeout_s=10.0)
        except (StackError, OSError) as exc:
            log.warning("could not record outcomes in the proxy store: %s", exc)
            return


def cells(cfg: ExperimentConfig, spec: str, folders: dict[str, str]) -> list[tuple[str, str, str | None]]:
    """The runs of one policy: (run folder relative to DIR, condition whose proxy it goes through, shift).

    First each condition in distribution (``<policy>/<condition>``), then each shifted world through the
    ``SHIFT_CONDITION`` proxy (``<policy>/shift-KIND=VALUE``).
    """
    out: list[tuple[str, str, str | None]] = [(f"{folders[spec]}/{c}", c, None) for c in cfg.conditions]
    out += [(f"{folders[spec]}/{w.slug}", SHIFT_CONDITION, str(w)) for w in cfg.shift_worlds()]
    return out


def calibration_cell(cfg: ExperimentConfig, spec: str, folders: dict[str, str]) -> tuple[str, str] | None:
    """The detection study's calibration run of one policy (run folder relative to DIR, condition), or None
    without ``--detection``: in distribution through the ``SHIFT_CONDITION`` proxy, ``cfg.n_calibration``
    episodes from seed ``cfg.calibration_seed``."""
    return (f"{folders[spec]}/{CALIBRATION_CELL}", SHIFT_CONDITION) if cfg.detection else None


def run_all(cfg: ExperimentConfig, out: Path, folders: dict[str, str], db: Path, token: str) -> dict[str, float]:
    """Run every (policy, condition) and (policy, shifted world); returns wall seconds per run folder
    (relative path)."""
    from safecontract.clients.runfolder import read_index
    from safecontract.clients.runner import RunConfig
    from safecontract.clients.runner import run as run_local

    groups = _plan_groups(cfg)
    walls: dict[str, float] = {}
    total = len(cfg.policies) * (len(cfg.conditions) + len(cfg.shifts) + int(cfg.detection))
    done = 0
    gi = 0
    while groups:
        group = groups.pop(0)
        stack = _start_stack(cfg, group, out, db, token, gi)
        gi += 1
        try:
            expected = _expected_names(stack, group)
            wrong = _misrouted(stack, group, cfg.conditions[0], expected)
            if wrong:
                if cfg.layout == "shared":
                    raise ExperimentError("the proxy does not forward the URL path to the policy server ("
                                          + "; ".join(wrong) + "); use --layout per-policy")
                log.warning("the proxy does not forward the URL path (%s): one policy server per policy instead",
                            "; ".join(wrong))
                stack.stop()
                groups = [[s] for s in group] + groups
                continue
            for spec in group:
                todo = [(rel, cond, shift, cfg.episodes, cfg.seed) for rel, cond, shift in cells(cfg, spec, folders)]
                cal = calibration_cell(cfg, spec, folders)
                if cal is not None:   # first: a policy's thresholds rest on them
                    todo.insert(0, (*cal, None, cfg.n_calibration, cfg.calibration_seed))
                for rel, cond, shift, episodes, seed in todo:
                    done += 1
                    if cfg.progress:
                        where = cond if shift is None else f"{shift} (through {cond})"
                        if rel.endswith(f"/{CALIBRATION_CELL}"):
                            where = f"detection calibration, seeds {seed}+ (through {cond})"
                        print(f"[{done}/{total}] {policy_label(spec)} / {where}", file=sys.stderr, flush=True)
                    # The shifted world is the robot's (its task); the policy server and proxy never hear of it.
                    task_kwargs = dict(cfg.task_kwargs) if shift is None else {**cfg.task_kwargs, "shift": shift}
                    # The runner posts each outcome while its session is open, so the record carries
                    # the proxy's own alarm count (the robot hears of an alarm one chunk late).
                    rc = RunConfig(task=cfg.task, server=stack.robot_url(None if is_url(spec) else spec, proxy=cond),
                                   episodes=episodes, seed=seed, out=str(out / rel),
                                   exec_steps=cfg.exec_steps, proxy_api=stack.api(cond), proxy_token=stack.token,
                                   workers=cfg.workers, task_kwargs=task_kwargs)
                    before = {i for i, r in read_index(out / rel).items() if not r.get("error")}
                    t0 = time.perf_counter()
                    if cfg.ray:
                        from safecontract.lab.ray_backend import run_ray

                        records = run_ray(rc, progress=cfg.progress)
                    else:
                        records = run_local(rc, progress=cfg.progress)
                    walls[rel] = round(time.perf_counter() - t0, 3)
                    post_missing_outcomes(stack, cond, [r for r in records if r["index"] not in before])
                    served = {r.get("server_policy") for r in records if not r.get("error")}
                    if served - {expected[spec]}:
                        raise ExperimentError(f"{rel}: episodes were served by {sorted(map(str, served))}, "
                                              f"not by {spec!r} ({expected[spec]!r})")
        finally:
            stack.stop()
    return walls


__all__ = ["calibration_cell", "cells", "post_missing_outcomes", "run_all"]
