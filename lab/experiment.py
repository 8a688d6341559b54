"""`safecontract experiment`: the founding paper's study (algorithms.md §6), reproducibly, plus what it lacked.

For one task and several policies, under several enforcement conditions, over the SAME seeds:

1. record expert demonstrations in-process (cached in the experiment folder);
2. calibrate the contract through a proxy's REST endpoint (``POST /v1/contracts/NAME/calibrate``), with
   the robot's hard envelope (PushT: [0, 512]²; ALOHA: the MJCF joint ranges of ``aloha_robot_profile``);
3. start a LocalStack (one policy server for the specs, one proxy per condition; condition ``none`` is
   the proxy in ``monitor`` mode: nothing enforced, violations and monitors still recorded) and run every
   (policy, condition) with the real openpi-client through its proxy (episode i: seed S+i);
4. analyse (`analyze_experiment`): success with Wilson CIs and Fisher p vs ``none``; violations, holds,
   alarms, jerk RMS and stall steps; monitor AUROCs with bootstrap CIs, Holm p-values and the
   recommendation (``select_monitors`` on the ``none`` runs' raw actions, like the paper's monitor runs);
   beyond the paper: episode-length AUROC, fixed-prefix AUROCs (k = 25, 50, 100 steps), and alarm lead
   times of the LLR CUSUM detector.

Folder ``DIR``::

    experiment.json          the configuration (checked on resume) and the policy -> folder map
    demos/demos.npz          expert demos (calibration format) + demos/summary.json
    contract.json            the calibrated contract as stored by the proxy; calibration.json its report
    stack/                   proxy.db (contracts, audit), logs/ of every service
    <policy>/<condition>/    a runner run folder (episodes.jsonl, episodes/NNNNN.npz, run.json)
    results.json, table.md, fig_auroc.png, fig_violations.png

Resume: rerunning the same command resumes every run folder (the runner skips finished episodes); the
demos and the contract are reused. A different configuration in an existing folder is an error.

Alarm lead time (documented choice): the recorded raw actions of each episode are replayed, chunk by
chunk as the robot executed them (the runner's ``chunk_start``), through a ``SafetyGuard`` built from the
stored contract in monitor mode. The detector sees only the raw executed steps' conformal p-values, exactly
as in the proxy, so the replay is deterministic and exact; the replayed alarm count is checked against the
proxy's per-chunk ``alarm`` flags the runner tallied (``replay_alarm_mismatches``). Only the last chunk
may legitimately differ by one alarm (the proxy scores its unexecuted tail; a proxy that observes a
chunk after answering it reports an alarm in the next response, which the last chunk never gets):
those are counted apart (``alarm_count_differs_on_last_chunk``). The alarm time is the first step of
the chunk whose observation raised it: the detector's own knowledge time, independent of when the
relay tells the robot (which may be one chunk later).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.clients.tasks import TASKS as task_registry
from safecontract.proxy.modes import MODES

log = logging.getLogger(__name__)

# condition name -> proxy mode: "none" is the proxy in monitor mode; every other mode is its own condition.
CONDITIONS: dict[str, str] = {"none": "monitor", **{m: m for m in MODES if m != "monitor"}}
TASKS: tuple[str, ...] = tuple(task_registry)
CONTRACT_NAME = "experiment"
CONFIG_FILE = "experiment.json"
RESULTS_FILE = "results.json"
TABLE_FILE = "table.md"
#: Demo seeds start here (+ S): disjoint from the evaluation seeds S .. S+N-1, so the contract is never
#: calibrated on the very initial states it is evaluated on.
DEMO_SEED_OFFSET = 1_000_000
DEFAULT_PREFIXES: tuple[int, ...] = (25, 50, 100)
#: Config keys that decide the results: they must match when an existing folder is resumed.
_IDENTITY_KEYS = ("task", "policies", "episodes", "seed", "conditions", "demos", "exec_steps", "task_kwargs",
                  "resamples", "alpha", "prefixes")


class ExperimentError(ValueError):
    """The experiment cannot run as asked (bad configuration, mismatching resume, wrong policy served)."""


@dataclass
class ExperimentConfig:
    """What to run. ``policies``: policy-server specs or ws:// URLs of running policy servers."""

    task: str
    policies: list[str]
    episodes: int
    out: str
    seed: int = 0
    conditions: list[str] = field(default_factory=lambda: ["none", "clip"])
    demos: int = 20
    exec_steps: int | None = None
    workers: int = 1
    ray: str | None = None  # Ray address ("auto", "local", "ray://..." or host:port); None = local processes
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    resamples: int = 2000
    alpha: float = 0.05
    prefixes: list[int] = field(default_factory=lambda: list(DEFAULT_PREFIXES))
    layout: str = "auto"  # "shared" | "per-policy" | "auto" (see _plan_groups)
    per_condition_selection: bool = False
    progress: bool = True
    rerun: bool = True  # each condition's proxy records DIR/recordings/<condition>-group<n>.rrd

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ExperimentError(f"unknown task {self.task!r}; choose one of {', '.join(TASKS)}")
        if not self.policies:
            raise ExperimentError("give at least one --policy")
        if len(set(self.policies)) != len(self.policies):
            raise ExperimentError("the same --policy is given twice")
        if self.episodes < 1:
            raise ExperimentError(f"--episodes must be >= 1, got {self.episodes}")
        if self.seed < 0:
            raise ExperimentError(f"--seed must be >= 0, got {self.seed}")
        unknown = [c for c in self.conditions if c not in CONDITIONS]
        if unknown:
            raise ExperimentError(f"unknown condition(s) {unknown}; choose from {', '.join(CONDITIONS)}")
        if "none" not in self.conditions:
            raise ExperimentError("--conditions must include 'none' (the monitor-only reference condition)")
        if len(set(self.conditions)) != len(self.conditions):
            raise ExperimentError("a condition is given twice")
        if self.demos < 2:
            raise ExperimentError(f"--demos must be >= 2 (calibration needs a holdout), got {self.demos}")
        if self.exec_steps is not None and self.exec_steps < 1:
            raise ExperimentError(f"--exec-steps must be >= 1, got {self.exec_steps}")
        if self.workers < 1:
            raise ExperimentError(f"--workers must be >= 1, got {self.workers}")
        if not 100 <= self.resamples <= 20_000:
            raise ExperimentError(f"--resamples must be in [100, 20000], got {self.resamples}")
        if not 0 < self.alpha < 1:
            raise ExperimentError(f"alpha must be in (0, 1), got {self.alpha}")
        if any(k < 4 for k in self.prefixes):
            raise ExperimentError(f"prefix lengths must be >= 4 steps, got {self.prefixes}")
        if self.layout not in ("auto", "shared", "per-policy"):
            raise ExperimentError(f"layout must be auto, shared or per-policy, got {self.layout!r}")

    def identity(self) -> dict[str, Any]:
        """The keys that decide the results (checked on resume), JSON-safe."""
        d = asdict(self)
        return json.loads(json.dumps({k: d[k] for k in _IDENTITY_KEYS}))


# ---------------------------------------------------------------------------------------------
# Names and labels
# ---------------------------------------------------------------------------------------------
def is_url(spec: str) -> bool:
    return spec.startswith(("ws://", "wss://"))


def policy_label(spec: str) -> str:
    """How a policy is shown in tables and figures. Fault profiles are labelled as what they are."""
    if is_url(spec):
        return f"{spec} (external policy server)"
    from safecontract.sim_server.policies import POLICY_REGISTRY, split_policy_spec

    base, faults = split_policy_spec(spec)
    if faults:
        return f"{spec} (synthetic fault profile)"
    if base in POLICY_REGISTRY:
        return f"{spec} (scripted)"
    if os.path.isdir(os.path.expanduser(base)):
        return f"{Path(base).name} (LeRobot checkpoint)"
    return spec


def policy_slugs(specs: Sequence[str]) -> dict[str, str]:
    """spec -> a folder name that is safe on every file system, unique within the experiment."""
    out: dict[str, str] = {}
    used: set[str] = set()
    for spec in specs:
        s = re.sub(r"[^A-Za-z0-9._+=-]+", "_", spec).strip("._") or "policy"
        s = s[:100]
        slug, n = s, 2
        while slug in used or slug in {"stack", "demos"}:
            slug, n = f"{s}-{n}", n + 1
        used.add(slug)
        out[spec] = slug
    return out


# ---------------------------------------------------------------------------------------------
# Config file (resume)
# ---------------------------------------------------------------------------------------------
def _prepare_folder(cfg: ExperimentConfig, out: Path) -> dict[str, str]:
    """Create/check DIR/experiment.json; returns the spec -> folder map."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / CONFIG_FILE
    ident = cfg.identity()
    if path.exists():
        try:
            prev = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ExperimentError(f"{path} is not valid JSON ({exc}); use another --out folder") from None
        prev_ident = prev.get("config", {})
        diff = [k for k in _IDENTITY_KEYS if prev_ident.get(k) != ident.get(k)]
        if diff:
            details = "; ".join(f"{k}: folder has {prev_ident.get(k)!r}, asked {ident.get(k)!r}" for k in diff)
            raise ExperimentError(f"{out} holds an experiment with another configuration ({details}). "
                                  "Resume with the same options or use another --out folder.")
        return dict(prev["folders"])
    folders = policy_slugs(cfg.policies)
    from safecontract._version import __version__

    body = {"config": ident, "folders": folders, "labels": {s: policy_label(s) for s in cfg.policies},
            "contract_name": CONTRACT_NAME, "demo_seed": cfg.seed + DEMO_SEED_OFFSET, "version": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    _write_json(path, body)
    return folders


def _write_json(path: Path, body: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=2) + "\n")
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Demos and calibration
# ---------------------------------------------------------------------------------------------
def envelope_for(task: str) -> tuple[list[float], list[float], list[str]]:
    """(lower, upper, joint names): the hard envelope a calibrated contract may never exceed."""
    if task == "pusht":
        return [0.0, 0.0], [512.0, 512.0], ["x", "y"]
    from safecontract.clients.robot_profile import aloha_robot_profile, canonical_aloha_task

    prof = aloha_robot_profile(canonical_aloha_task(task))
    return [float(x) for x in prof["lower"]], [float(x) for x in prof["upper"]], list(prof["joint_names"])


def ensure_demos(cfg: ExperimentConfig, out: Path) -> list[np.ndarray]:
    """The expert demos of DIR/demos/demos.npz, recorded first if absent.

    Demos run to the task's own time limit (``max_steps`` of ``task_kwargs`` is an evaluation cap, not
    a property of the expert): a calibration set of complete, successful expert episodes.
    """
    from safecontract.lab.demos import load_demos, record_demos

    path = out / "demos" / "demos.npz"
    if path.exists():
        return load_demos(path)
    demo_kw = {k: v for k, v in cfg.task_kwargs.items() if k != "max_steps"}
    summary = record_demos(cfg.task, cfg.demos, cfg.seed + DEMO_SEED_OFFSET, path, workers=min(cfg.workers, cfg.demos),
                           task_kw=demo_kw, progress=cfg.progress)
    _write_json(out / "demos" / "summary.json", {"attempted": summary.attempted, "kept": summary.kept,
                                                  "successes": summary.successes, "frames": summary.frames,
                                                  "seed": cfg.seed + DEMO_SEED_OFFSET, "records": summary.records})
    if summary.kept < 2:
        raise ExperimentError(f"only {summary.kept} of {summary.attempted} expert demos succeeded; "
                              "calibration needs at least 2 (raise --demos)")
    return load_demos(path)


def _contract_core(body: dict[str, Any]) -> dict[str, Any]:
    """The parts of a contract body that decide enforcement (volatile provenance left out)."""
    keys = ("lower", "upper", "max_delta", "max_accel", "max_jerk", "joint_names", "name")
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
    from safecontract.wire import msgpack_numpy as wire
    from safecontract.lab.stack import LocalStack, ProxySpec, StackError

    saved_path = out / "contract.json"
    saved = json.loads(saved_path.read_text()) if saved_path.exists() else None
    lower, upper, names = envelope_for(cfg.task)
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
            if _contract_core(body) == _contract_core(saved):
                return saved
        payload = {"episodes": [np.asarray(d, dtype=np.float64) for d in demos], "alpha": cfg.alpha,
                   "seed": cfg.seed, "envelope": {"lower": lower, "upper": upper}, "joint_names": names}
        answer = stack.request("calibrate", "POST", f"/v1/contracts/{CONTRACT_NAME}/calibrate",
                               wire.packb(payload), content_type="application/msgpack")
    contract = answer["contract"]
    if saved is not None and _contract_core(saved) != _contract_core(contract):
        raise ExperimentError(f"{out}: re-calibrating from the cached demos gave another contract than the "
                              "one the finished episodes ran under (contract.json); use another --out folder")
    _write_json(saved_path, contract)
    _write_json(out / "calibration.json", {"version": answer.get("version"), "report": answer.get("report"),
                                           "table": answer.get("table")})
    return contract


# ---------------------------------------------------------------------------------------------
# Stacks and runs
# ---------------------------------------------------------------------------------------------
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
        if recordings is None or not cfg.rerun:
            return ()
        recordings.mkdir(parents=True, exist_ok=True)
        return ("--rerun", "save", str(recordings / f"{c}-group{group}.rrd"))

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
    """Extra policy-server options: fault state must carry from the step the robot really executed last."""
    return ("--executed-steps", str(cfg.exec_steps)) if cfg.exec_steps else ()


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


def _post_missing_outcomes(stack: Any, cond: str, records: list[dict[str, Any]]) -> None:
    """Record the episodes' outcomes in the proxy's audit store (POST /v1/sessions/{id}/outcome).

    The stack's proxies require its bearer token for that POST. The runner would send it only as its
    ``api_key``, which also goes into every robot's WebSocket handshake (and on to the upstream), so
    the runner gets no proxy API and the driver posts after each run; the proxy accepts an outcome
    for a closed session. ``records``: only the episodes this invocation ran (no duplicates on resume).
    """
    from safecontract.lab.stack import StackError

    for rec in records:
        if rec.get("outcome_posted") or not rec.get("session_id") or rec.get("error"):
            continue
        try:
            stack.request(cond, "POST", f"/v1/sessions/{rec['session_id']}/outcome",
                          {"success": bool(rec["success"]), "steps": int(rec["steps"]), "coverage": rec.get("coverage")},
                          timeout_s=10.0)
        except (StackError, OSError) as exc:
            log.warning("could not record outcomes in the proxy store: %s", exc)
            return


def run_all(cfg: ExperimentConfig, out: Path, folders: dict[str, str], db: Path, token: str) -> dict[str, float]:
    """Run every (policy, condition); returns wall seconds per run folder (relative path)."""
    from safecontract.clients.runner import RunConfig, read_index, run as run_local

    groups = _plan_groups(cfg)
    walls: dict[str, float] = {}
    total = len(cfg.policies) * len(cfg.conditions)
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
                for cond in cfg.conditions:
                    done += 1
                    rel = f"{folders[spec]}/{cond}"
                    if cfg.progress:
                        print(f"[{done}/{total}] {policy_label(spec)} / {cond}", file=sys.stderr, flush=True)
                    rc = RunConfig(task=cfg.task, server=stack.robot_url(None if is_url(spec) else spec, proxy=cond),
                                   episodes=cfg.episodes, seed=cfg.seed, out=str(out / rel),
                                   exec_steps=cfg.exec_steps, proxy_api=None, workers=cfg.workers,
                                   task_kwargs=dict(cfg.task_kwargs))
                    before = {i for i, r in read_index(out / rel).items() if not r.get("error")}
                    t0 = time.perf_counter()
                    if cfg.ray:
                        from safecontract.lab.ray_backend import run_ray

                        records = run_ray(rc, progress=cfg.progress)
                    else:
                        records = run_local(rc, progress=cfg.progress)
                    walls[rel] = round(time.perf_counter() - t0, 3)
                    _post_missing_outcomes(stack, cond, [r for r in records if r["index"] not in before])
                    served = {r.get("server_policy") for r in records if not r.get("error")}
                    if served - {expected[spec]}:
                        raise ExperimentError(f"{rel}: episodes were served by {sorted(map(str, served))}, "
                                              f"not by {spec!r} ({expected[spec]!r})")
        finally:
            stack.stop()
    return walls


def run_experiment(cfg: ExperimentConfig) -> dict[str, Any]:
    """Run (or resume) the experiment and write results.json, table.md and the figures. Returns results."""
    import secrets

    cfg.validate()
    t0 = time.perf_counter()
    out = Path(cfg.out)
    folders = _prepare_folder(cfg, out)
    (out / "stack").mkdir(exist_ok=True)
    db = out / "stack" / "proxy.db"
    token = secrets.token_urlsafe(24)
    ray_started = False
    if cfg.ray:
        from safecontract.lab.ray_backend import connect

        ray_started = connect(cfg.ray, num_cpus=cfg.workers)  # --workers bounds a local Ray instance too
    try:
        t_demo = time.perf_counter()
        demos = ensure_demos(cfg, out)
        contract = calibrate_via_proxy(cfg, out, demos, db, token)
        t_demo = time.perf_counter() - t_demo
        walls = run_all(cfg, out, folders, db, token)
    finally:
        if ray_started:
            import ray

            ray.shutdown()
    results = analyze_experiment(out, cfg, folders, contract, demos)
    results["timings"] = {"demos_and_calibration_s": round(t_demo, 3), "runs_s": walls,
                          "total_s": round(time.perf_counter() - t0, 3)}
    write_outputs(out, results)
    return results


def write_outputs(out: Path, results: dict[str, Any]) -> None:
    from safecontract.lab.report import render_table, write_figures

    _write_json(out / RESULTS_FILE, results)
    (out / TABLE_FILE).write_text(render_table(results))
    write_figures(results, out)


# ---------------------------------------------------------------------------------------------
# Analysis (pure: reads run folders, no services)
# ---------------------------------------------------------------------------------------------
def monitor_config_for(contract: dict[str, Any], demos: Sequence[np.ndarray]) -> Any:
    """Monitor thresholds for the offline analysis: the contract's stored ones, else derived from the demos
    in their own units (guard.monitor_config_from_demos), never the library defaults (px-sized for ALOHA)."""
    from safecontract.proxy.contract import Contract
    from safecontract.proxy.guard import monitor_config_from_demos
    from safecontract.proxy.monitors import MonitorConfig

    c = Contract.from_dict(contract)
    if "monitors" in c.metadata:
        return MonitorConfig.from_dict(c.metadata["monitors"])
    return monitor_config_from_demos(demos, c)


def _finished(run_dir: Path, episodes: int) -> list[tuple[dict[str, Any], dict[str, np.ndarray]]]:
    """(record, arrays) of episodes 0..episodes-1 that ended without an infrastructure error."""
    from safecontract.clients.runner import load_episode, read_index

    index = read_index(run_dir)
    out = []
    for i in range(episodes):
        rec = index.get(i)
        if rec is None or rec.get("error"):
            continue
        out.append((rec, load_episode(run_dir, i)))
    return out


def _r(x: float | None, nd: int = 6) -> float | None:
    """Round for the results file (stable across platforms' last-bit float noise); None stays None."""
    if x is None or not math.isfinite(float(x)):
        return None
    return round(float(x), nd)


def condition_summary(eps: list[tuple[dict[str, Any], dict[str, np.ndarray]]], config: Any, errors: int) -> dict[str, Any]:
    """Success, violations, holds, alarms, jerk RMS and stall steps of one (policy, condition) run.

    Jerk RMS and stall steps are computed on the EXECUTED actions (what the robot did under enforcement).
    """
    from safecontract.proxy.monitors import episode_metrics
    from safecontract.proxy.stats import wilson_ci

    n = len(eps)
    k = sum(1 for r, _ in eps if r.get("success"))
    viol: Counter = Counter()
    holds = alarms = modified = 0
    jerk: list[float] = []
    stall = 0
    for rec, arrs in eps:
        s = rec.get("safety") or {}
        viol.update({str(kind): int(v) for kind, v in (s.get("violations") or {}).items()})
        holds += int(s.get("holds", 0) or 0)
        alarms += int(s.get("alarms", 0) or 0)
        modified += int(s.get("modified_steps", 0) or 0)
        ex = np.asarray(arrs["executed_actions"], dtype=np.float64)
        if ex.shape[0] >= 1:
            m = episode_metrics(ex, config)
            jerk.append(m["jerk_rms"])
            stall += int(round(m["stall_rate"] * ex.shape[0]))
    lo, hi = wilson_ci(k, n) if n else (None, None)
    return {"episodes": n, "successes": k, "success_rate": _r(k / n) if n else None,
            "wilson_ci95": [_r(lo), _r(hi)] if n else None, "errors": errors,
            "violations": dict(sorted(viol.items())), "violations_total": int(sum(viol.values())),
            "holds": holds, "alarms": alarms, "modified_steps": modified,
            "mean_jerk_rms": _r(float(np.mean(jerk))) if jerk else None, "total_stall_steps": stall,
            "mean_steps": _r(float(np.mean([r["steps"] for r, _ in eps]))) if eps else None}


def _selection(episodes: list[dict[str, Any]], config: Any, resamples: int, seed: int, alpha: float) -> dict[str, Any]:
    """select_monitors on (success, actions) episodes; {'error': why} when it refuses (too few per class)."""
    from safecontract.proxy.select import select_monitors

    if not episodes:
        return {"error": "no finished episodes"}
    body = {"episodes": episodes, "config": config.to_dict(), "alpha": alpha,
            "bootstrap": {"resamples": resamples, "seed": seed}}
    try:
        res = select_monitors(body)
    except ValueError as exc:
        return {"error": str(exc)}
    res.pop("settings", None)  # the experiment records its settings once
    return _round_tree(res)


def _round_tree(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _round_tree(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_round_tree(v) for v in x]
    if isinstance(x, float):
        return _r(x)
    return x


def _body_episodes(eps: list[tuple[dict[str, Any], dict[str, np.ndarray]]], prefix: int | None = None) -> list[dict[str, Any]]:
    out = []
    for rec, arrs in eps:
        raw = np.asarray(arrs["raw_actions"], dtype=np.float64)
        if prefix is not None:
            if raw.shape[0] < prefix:
                continue  # ended before k: not "still running at k"
            raw = raw[:prefix]
        if raw.ndim == 2 and raw.shape[0] >= 1:
            out.append({"success": bool(rec["success"]), "actions": raw.tolist()})
    return out


def replay_alarms(eps: list[tuple[dict[str, Any], dict[str, np.ndarray]]], contract: dict[str, Any],
                  exec_steps: int | None) -> dict[str, Any]:
    """Alarm lead times of the LLR CUSUM by exact replay of the raw executed chunks (module docstring)."""
    from safecontract.proxy.contract import Contract
    from safecontract.proxy.guard import SafetyGuard
    from safecontract.proxy.stats import wilson_ci

    c = Contract.from_dict(contract)
    guards: dict[int | None, SafetyGuard] = {}
    lead: list[int] = []
    fail_n = fail_alarmed = succ_n = succ_alarmed = mismatches = tail_alarms = 0
    first_alarm_steps: list[int | None] = []
    for rec, arrs in eps:
        raw = np.asarray(arrs["raw_actions"], dtype=np.float64)
        starts = np.flatnonzero(np.asarray(arrs.get("chunk_start", np.zeros(0, bool)), dtype=bool))
        k = rec.get("exec_steps") or exec_steps
        if raw.shape[0] == 0:
            continue
        if starts.size == 0 or starts[0] != 0:
            starts = np.arange(0, raw.shape[0], int(k or raw.shape[0]))
        guard = guards.get(k)
        if guard is None:
            guard = guards[k] = SafetyGuard(c, "monitor", executed_steps=k)
        guard.reset()
        first: int | None = None
        n_alarms = 0
        last_alarm = False
        bounds = list(starts) + [raw.shape[0]]
        for a, b in zip(bounds[:-1], bounds[1:]):
            _, report = guard.step(raw[a:b])
            last_alarm = bool(report.alarm)
            if report.alarm:
                n_alarms += 1
                if first is None:
                    first = int(a)
        recorded = (rec.get("safety") or {}).get("alarms")
        if recorded is not None and int(recorded) != n_alarms:
            # Only the last chunk may legitimately disagree: (a) the proxy scores all K steps of it
            # while the robot may have stopped inside it (one more proxy alarm, on steps never
            # executed); (b) a proxy that observes a chunk after answering it tells the robot about an
            # alarm in the NEXT response, so an alarm on the last chunk never reaches the robot's tally.
            truncated = k is not None and bounds[-1] - bounds[-2] < int(k)
            diff = int(recorded) - n_alarms
            if (diff == 1 and truncated) or (diff == -1 and last_alarm):
                tail_alarms += 1
            else:
                mismatches += 1
        first_alarm_steps.append(first)
        if rec.get("success"):
            succ_n += 1
            succ_alarmed += int(first is not None)
        else:
            fail_n += 1
            if first is not None:
                fail_alarmed += 1
                lead.append(int(raw.shape[0]) - first)

    def rate(k: int, n: int) -> dict[str, Any]:
        if n == 0:
            return {"k": 0, "n": 0, "rate": None, "wilson_ci95": None}
        lo, hi = wilson_ci(k, n)
        return {"k": k, "n": n, "rate": _r(k / n), "wilson_ci95": [_r(lo), _r(hi)]}

    q = (np.percentile(lead, [0, 25, 50, 75, 100]).tolist() if lead else [None] * 5)
    return {"detector": "bernoulli_llr_cusum", "method": "replay", "detection_on_failures": rate(fail_alarmed, fail_n),
            "false_alarms_on_successes": rate(succ_alarmed, succ_n),
            "lead_time_steps": {"values": sorted(lead), "min": _r(q[0]), "q25": _r(q[1]), "median": _r(q[2]),
                                "q75": _r(q[3]), "max": _r(q[4])},
            "replay_alarm_mismatches": mismatches, "alarm_count_differs_on_last_chunk": tail_alarms}


def analyze_experiment(out: Path, cfg: ExperimentConfig, folders: dict[str, str], contract: dict[str, Any],
                       demos: Sequence[np.ndarray]) -> dict[str, Any]:
    """results.json's body (no timings) from the run folders under `out`."""
    from safecontract.proxy.monitors import BASELINE_METRICS, CORRECTED_METRICS, PAPER_METRICS
    from safecontract.proxy.stats import fisher_exact_p
    from safecontract.clients.runner import read_index

    config = monitor_config_for(contract, demos)
    policies: dict[str, Any] = {}
    for spec in cfg.policies:
        conds: dict[str, Any] = {}
        none_eps: list[Any] = []
        per_cond_eps: dict[str, Any] = {}
        for cond in cfg.conditions:
            run_dir = out / folders[spec] / cond
            eps = _finished(run_dir, cfg.episodes)
            index = read_index(run_dir)
            errors = sum(1 for i in range(cfg.episodes) if (index.get(i) or {}).get("error"))
            missing = sum(1 for i in range(cfg.episodes) if i not in index)
            summ = condition_summary(eps, config, errors)
            summ["missing"] = missing
            summ["folder"] = f"{folders[spec]}/{cond}"
            conds[cond] = summ
            per_cond_eps[cond] = eps
            if cond == "none":
                none_eps = eps
        ref = conds["none"]
        for cond, summ in conds.items():
            if cond == "none" or not summ["episodes"] or not ref["episodes"]:
                summ["fisher_p_vs_none"] = None
                continue
            summ["fisher_p_vs_none"] = _r(fisher_exact_p(summ["successes"], summ["episodes"],
                                                         ref["successes"], ref["episodes"]))
        selection = _selection(_body_episodes(none_eps), config, cfg.resamples, cfg.seed, cfg.alpha)
        prefixes = {str(k): _selection(_body_episodes(none_eps, k), config, cfg.resamples, cfg.seed, cfg.alpha)
                    for k in cfg.prefixes}
        for k, sel in prefixes.items():
            sel["n_running"] = sum(1 for r, a in none_eps if np.asarray(a["raw_actions"]).shape[0] >= int(k))
        entry: dict[str, Any] = {
            "label": policy_label(spec), "folder": folders[spec], "conditions": conds,
            "selection": selection, "prefix_selection": prefixes,
            "alarms": {cond: replay_alarms(per_cond_eps[cond], contract, cfg.exec_steps) for cond in cfg.conditions},
        }
        if cfg.per_condition_selection:
            entry["selection_by_condition"] = {
                cond: _selection(_body_episodes(per_cond_eps[cond]), config, cfg.resamples, cfg.seed, cfg.alpha)
                for cond in cfg.conditions if cond != "none"}
        policies[spec] = entry
    # Rounded (6 d.p.) and with non-finite values as None: strict JSON, stable across platforms.
    return _round_tree({
        "experiment": {**cfg.identity(), "seeds": [cfg.seed, cfg.seed + cfg.episodes - 1],
                       "demo_seed": cfg.seed + DEMO_SEED_OFFSET, "n_demos": len(demos),
                       "contract": {"name": contract.get("name"), "lower": contract.get("lower"),
                                    "upper": contract.get("upper"), "max_delta": contract.get("max_delta")},
                       "monitor_config": config.to_dict(),
                       "condition_modes": {c: CONDITIONS[c] for c in cfg.conditions}},
        "metrics": {"paper": list(PAPER_METRICS), "corrected": list(CORRECTED_METRICS),
                    "baseline": list(BASELINE_METRICS)},
        "policies": policies,
    })


def analyze_folder(out: str | Path) -> dict[str, Any]:
    """Re-analyse an existing experiment folder (no runs) and rewrite its outputs; returns the results."""
    from safecontract.lab.demos import load_demos

    out = Path(out)
    meta = json.loads((out / CONFIG_FILE).read_text())
    ident = meta["config"]
    cfg = ExperimentConfig(out=str(out), **{k: ident[k] for k in _IDENTITY_KEYS})
    contract = json.loads((out / "contract.json").read_text())
    results = analyze_experiment(out, cfg, meta["folders"], contract, load_demos(out / "demos" / "demos.npz"))
    prev = out / RESULTS_FILE
    if prev.exists():  # keep the timings of the run that produced the episodes
        try:
            timings = json.loads(prev.read_text()).get("timings")
        except json.JSONDecodeError:
            timings = None
        if timings is not None:
            results["timings"] = timings
    write_outputs(out, results)
    return results


__all__ = ["CONDITIONS", "ExperimentConfig", "ExperimentError", "analyze_experiment", "analyze_folder",
           "calibrate_via_proxy", "condition_summary", "ensure_demos", "envelope_for", "policy_label",
           "policy_slugs", "replay_alarms", "run_experiment"]
