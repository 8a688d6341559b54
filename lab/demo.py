"""`safecontract demo`: the main job, end to end, on embedded defaults.

1. records PushT demonstrations with the scripted expert (cached after the first run);
2. starts a policy server (serving every fault profile by URL path) and the safety proxy as local
   processes on free loopback ports;
3. calibrates a contract through the proxy's REST endpoint and prints the calibration report;
4. runs seeded episodes of every profile through the proxy with the real openpi client (live
   progress bar);
5. posts the labelled episodes to `POST /v1/monitors/select` and prints, per profile, success,
   violations by kind, holds, alarms and the monitor ranking;
6. writes everything to a run folder and stops every process, also on Ctrl-C.

The fault profiles are **synthetic** transformations of the expert's chunks (sim_server/policies/faults.py),
chosen so the demo shows successes and failures of different kinds; none of them is a model of a real
policy architecture.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.lab.demos import DEFAULT_DEMOS
from safecontract.wire.json_safe import json_safe

#: Default synthetic fault profiles of the demo per task (spec -> what it imitates).
TASK_PROFILES: dict[str, dict[str, str]] = {
    "pusht": {
        "pusht-expert+noise:sigma=4": "jittery actions (i.i.d. Gaussian noise, 4 px)",
        "pusht-expert+stall": "smooth but stuck (random freezes)",
    },
    "aloha-transfer-cube": {
        "aloha-expert": "the scripted expert, unchanged",
        "aloha-expert+noise:sigma=0.03": "jittery joint targets (0.03 rad noise)",
    },
    "aloha-insertion": {
        "aloha-expert": "the scripted expert, unchanged",
        "aloha-expert+noise:sigma=0.03": "jittery joint targets (0.03 rad noise)",
    },
}
DEFAULT_PROFILES = TASK_PROFILES["pusht"]
CONTRACT_NAME = "pusht-demo"


def task_envelope(task: str) -> dict[str, Any]:
    """The hard envelope calibration may never exceed (PushT's workspace, ALOHA's MJCF joint limits)
    and the task's ``state_key``: its robot profile (clients/robot_profile.py)."""
    from safecontract.clients.robot_profile import robot_profile_for

    prof = robot_profile_for(task)
    return {"lower": prof["lower"], "upper": prof["upper"], "joint_names": prof["joint_names"],
            "source": prof["source"], "state_key": prof.get("state_key")}


@dataclass
class DemoOptions:
    out: Path | None = None
    task: str = "pusht"
    episodes: int = 12
    seed: int = 0
    profiles: list[str] = field(default_factory=lambda: list(DEFAULT_PROFILES))
    demo_episodes: int = DEFAULT_DEMOS  # enough held-out episodes for the alarm's beta (lab/demos.py)
    demo_seed: int = 10_000
    workers: int = 2
    mode: str = "clip"
    alpha: float = 0.05  # soft tier (monitored): the alpha-conformal box
    beta: float = 0.05  # alarm budget: P(a nominal episode alarms) <= beta
    policy_server: str | None = None  # use a running policy server instead of starting one
    rerun: list[str] = field(default_factory=lambda: ["save"])
    cache_dir: Path | None = None
    quiet: bool = False


def cache_dir(opts: DemoOptions) -> Path:
    if opts.cache_dir is not None:
        return Path(opts.cache_dir)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "safecontract"


def demonstrations(opts: DemoOptions, say) -> tuple[list[np.ndarray], Path, bool]:
    """Expert demos for calibration: loaded from the cache, or recorded (and cached) now."""
    from safecontract.formats import load_episodes
    from safecontract.lab.demos import record_demos

    path = cache_dir(opts) / "demos" / f"{opts.task}-expert-n{opts.demo_episodes}-seed{opts.demo_seed}.npz"
    if path.exists():
        return load_episodes(path), path, True
    say(f"recording {opts.demo_episodes} {opts.task} expert demonstrations (once; cached in {path.parent}) ...")
    summary = record_demos(opts.task, opts.demo_episodes, opts.demo_seed, path, workers=opts.workers,
                           progress=not opts.quiet)
    say(summary.format())
    return load_episodes(path), path, False


def _slug(spec: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in spec)


def run_demo(opts: DemoOptions) -> int:
    from safecontract.clients.runfolder import select_body_from_run, summarize
    from safecontract.clients.runner import RunConfig, run
    from safecontract.lab.demos import calibration_payload, min_alarm_episodes
    from safecontract.lab.stack import LocalStack, ProxySpec
    from safecontract.proxy.calibrate import CalibrationReport
    from safecontract.proxy.select import format_ranking_table
    from safecontract.wire.msgpack_numpy import packb

    t_start = time.perf_counter()
    out = Path(opts.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")).resolve()
    out.mkdir(parents=True, exist_ok=True)

    def say(msg: str = "") -> None:
        if not opts.quiet:
            print(msg, flush=True)

    contract_name = f"{opts.task}-demo"
    known = TASK_PROFILES.get(opts.task, {})
    say(f"SafeContract demo ({opts.task}) -> {out}")
    say("profiles (synthetic fault profiles of the scripted expert, not real architectures):")
    for spec in opts.profiles:
        say(f"  {spec:<34} {known.get(spec, '')}")

    # 1. demonstrations
    episodes, demo_path, cached = demonstrations(opts, say)
    say(f"demonstrations: {len(episodes)} episodes, {sum(len(e) for e in episodes):,} frames "
        f"({'cached' if cached else 'recorded'}: {demo_path})")
    if len(episodes) < min_alarm_episodes(opts.beta):
        say(f"WARNING: {len(episodes)} demonstrations are fewer than the {min_alarm_episodes(opts.beta)} episodes "
            f"the alarm guarantee at beta={opts.beta:g} needs; raise --demos")

    # 2. services
    extra: list[str] = []
    for item in opts.rerun:
        kind, _, arg = item.partition("=")
        if kind == "off":
            continue
        if kind == "save":
            extra += ["--rerun", "save", arg or str(out / "rerun.rrd")]
        elif kind in ("web", "spawn"):
            extra += ["--rerun", kind]
        elif kind == "connect":
            extra += ["--rerun", "connect", *([arg] if arg else [])]
        else:
            raise ValueError(f"unknown --rerun output {item!r} (save[=FILE], web, spawn, connect[=URL], off)")
    proxies = {opts.mode: ProxySpec(mode=opts.mode, contract=contract_name, extra_args=tuple(extra))}
    if opts.policy_server:
        stack = LocalStack(out, upstream=opts.policy_server, proxies=proxies)
    else:
        stack = LocalStack(out, policies=opts.profiles, proxies=proxies)
    results: dict[str, Any] = {"options": json_safe(asdict(opts)), "profiles": {}}
    with stack:
        say(f"policy server: {stack.upstream}   proxy: {stack.api(opts.mode)} (mode {opts.mode})   "
            f"logs: {stack.log_dir}")
        if any(r.partition("=")[0] == "web" for r in opts.rerun):
            web = _viewer_url(stack.log_dir / f"proxy-{opts.mode}.log")
            say(f"live Rerun viewer: {web or 'see ' + str(stack.log_dir / f'proxy-{opts.mode}.log')}")

        # 3. calibrate through the proxy's REST endpoint (msgpack-numpy: no giant JSON)
        envelope = task_envelope(opts.task)
        body = packb(calibration_payload(opts.task, episodes, alpha=opts.alpha, beta=opts.beta, seed=0))
        answer = stack.request(opts.mode, "POST", f"/v1/contracts/{contract_name}/calibrate", body,
                               content_type="application/msgpack")
        report = CalibrationReport.from_dict(answer["report"])
        # Offline selection must score episodes with the same thresholds the proxy monitored with.
        monitor_config = (answer["contract"].get("metadata") or {}).get("monitors")
        (out / "contract.json").write_text(json.dumps(answer["contract"], indent=2))
        (out / "calibration.json").write_text(json.dumps(answer["report"], indent=2))
        say(f"\n== calibration (POST /v1/contracts/{contract_name}/calibrate; envelope: {envelope['source']}; "
            f"state_key: {envelope['state_key']}) ==")
        say(report.format_table())

        # 4. episodes through the proxy
        for spec in opts.profiles:
            run_dir = out / "episodes" / _slug(spec)
            say(f"\n== {spec}: {opts.episodes} episodes through the proxy ==")
            cfg = RunConfig(task=opts.task, server=stack.robot_url(spec, proxy=opts.mode), episodes=opts.episodes,
                            seed=opts.seed, out=str(run_dir), proxy_api=stack.api(opts.mode), workers=opts.workers,
                            proxy_token=stack.token)
            records = run(cfg, progress=not opts.quiet)
            summary = summarize(records)
            entry: dict[str, Any] = {"run_dir": str(run_dir), "summary": summary}
            # 5. monitor selection through the proxy's REST endpoint
            try:
                sel_body = select_body_from_run(run_dir, config=monitor_config)
                entry["selection"] = stack.request(opts.mode, "POST", "/v1/monitors/select", sel_body)
            except Exception as exc:  # noqa: BLE001 (too few successes/failures for AUROC: say so, keep going)
                entry["selection_error"] = str(exc)
            results["profiles"][spec] = entry

        # All profiles pooled: more episodes of both classes than any single profile has.
        pooled: list[dict[str, Any]] = []
        for entry in results["profiles"].values():
            try:
                pooled += select_body_from_run(entry["run_dir"], config=monitor_config)["episodes"]
            except ValueError:
                pass
        try:
            results["pooled_selection"] = stack.request(
                opts.mode, "POST", "/v1/monitors/select",
                {"episodes": pooled, "bootstrap": {"resamples": 2000, "seed": 0},
                 **({"config": monitor_config} if monitor_config else {})})
        except Exception as exc:  # noqa: BLE001 (the pooled ranking is optional: say why, keep going)
            results["pooled_selection_error"] = str(exc)

        sessions = stack.request(opts.mode, "GET", "/v1/sessions")
        results["sessions"] = len(sessions.get("sessions", sessions)) if isinstance(sessions, dict) else len(sessions)

    results["wall_s"] = time.perf_counter() - t_start
    (out / "summary.json").write_text(json.dumps(json_safe(results), indent=2))
    say(format_demo_summary(results, format_ranking_table))
    say(f"\nrun folder: {out}")
    if (out / "rerun.rrd").exists():
        say(f"recording:  {out / 'rerun.rrd'}   (open with: rerun {out / 'rerun.rrd'})")
    say(f"demo finished in {results['wall_s']:.0f} s")
    return 0


def _viewer_url(log_path: Path, wait_s: float = 10.0) -> str | None:
    """The web viewer URL the proxy printed at start-up ("Rerun web viewer: http://...")."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        try:
            for line in log_path.read_text().splitlines():
                if line.startswith("Rerun web viewer: http://"):
                    return line.split(": ", 1)[1].strip()
        except OSError:
            pass
        time.sleep(0.1)
    return None


def format_demo_summary(results: dict[str, Any], format_ranking_table) -> str:
    from safecontract.proxy.stats import wilson_ci

    lines = ["", "== summary (synthetic fault profiles of the scripted expert) =="]
    header = (f"{'profile':<34} {'success':>9} {'95% CI':>13} {'steps':>6}  {'violations by kind':<34} "
              f"{'holds':>5} {'alarms':>6}")
    lines += [header, "-" * len(header)]
    for spec, entry in results["profiles"].items():
        s = entry["summary"]
        n, k = int(s.get("episodes", 0)), int(s.get("successes", 0))
        lo, hi = wilson_ci(k, n) if n else (float("nan"), float("nan"))
        kinds = s.get("violations") or {}
        viol = ", ".join(f"{kk} {vv:,}" for kk, vv in sorted(kinds.items())) or "none"
        lines.append(f"{spec:<34} {k:>3}/{n:<5} [{lo:.2f}, {hi:.2f}] {(s.get('mean_steps') or float('nan')):>6.0f}  "
                     f"{viol:<34} {int(s.get('holds', 0)):>5} {int(s.get('alarms', 0)):>6}")
    for spec, entry in results["profiles"].items():
        lines.append(f"\n-- monitor ranking for {spec} (AUROC for predicting failure, 95% bootstrap CI) --")
        if "selection" in entry:
            lines.append(format_ranking_table(entry["selection"]))
        else:
            lines.append(f"not available: {_short_error(entry.get('selection_error'))}")
    lines.append("\n-- monitor ranking, all profiles pooled --")
    if "pooled_selection" in results:
        lines.append(format_ranking_table(results["pooled_selection"]))
    else:
        lines.append(f"not available: {_short_error(results.get('pooled_selection_error'))}")
    return "\n".join(lines)


def _short_error(err: str | None) -> str:
    """The human part of a REST error ("HTTP 422: {"detail": "..."}" -> the detail)."""
    if not err:
        return "unknown error"
    if "{" in err:
        try:
            return str(json.loads(err[err.index("{"):]).get("detail", err))
        except (ValueError, AttributeError):
            pass
    return err


__all__: Sequence[str] = ("DEFAULT_PROFILES", "TASK_PROFILES", "DemoOptions", "run_demo", "task_envelope")
