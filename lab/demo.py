"""`safecontract demo`: the main job, end to end, on embedded defaults, in about a minute (2 cores).

1. records the task's expert demonstrations in-process (cached after the first run);
2. starts a policy server (serving every failure source by URL path, its policies in one worker
   process per ``--workers``, so the CPU-bound scripted expert plans on every core) and the safety
   proxy, as local processes on free loopback ports;
3. calibrates a contract through the proxy's REST endpoint and prints the calibration report;
4. runs seeded episodes of every source through the proxy with the real openpi client; the robot
   sends its rendered camera frame with each chunk's observation, so the recording shows what the
   robot saw beside the raw and enforced actions;
5. ranks the monitors per source through ``POST /v1/monitors/select`` (whole episodes, and their first
   ``PREFIX_STEPS`` steps: the length-free check), and prints the finding, one reading per signature,
   the length-confound check and the trust numbers (``lab/demo_summary.py``);
6. writes everything to a run folder (summary.json, the AUROC heat map, rerun.rrd, the episodes) and
   stops every process, also on Ctrl-C.

The sources (``lab/demo_sources.py``) are learned LeRobot checkpoints when at least two are found on
disk, otherwise **synthetic** fault profiles of the scripted expert; the demo says which.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.lab.demo_sources import TASK_PROFILES, Sources, resolve_sources
from safecontract.lab.demos import DEFAULT_DEMOS
from safecontract.wire.json_safe import json_safe

DEFAULT_PROFILES = TASK_PROFILES["pusht"]
#: Episodes per source: with the synthetic PushT defaults, at least 5 successes and 5 failures each.
DEFAULT_EPISODES = 20
#: The length-free check ranks the monitors on every episode's first PREFIX_STEPS steps (the
#: scripted PushT expert needs >= 80 steps, so every episode is still running at 50).
PREFIX_STEPS = 50
#: Episodes of the task's expert alone (the nominal reference row of the trust numbers). The scripted
#: PushT expert needs ~1 s of CPU per episode; 10 keep the demo inside its time budget.
DEFAULT_NOMINAL_EPISODES = 10
BOOTSTRAP = {"resamples": 2000, "seed": 0}


@dataclass
class DemoOptions:
    out: Path | None = None
    task: str = "pusht"
    episodes: int = DEFAULT_EPISODES
    nominal_episodes: int = DEFAULT_NOMINAL_EPISODES  # the task's expert alone: the trust reference (0: none)
    seed: int = 0
    profiles: list[str] | None = None  # None: resolve_sources (learned checkpoints, else synthetic profiles)
    demo_episodes: int = DEFAULT_DEMOS  # enough held-out episodes for the alarm's beta (lab/demos.py)
    demo_seed: int = 10_000
    workers: int = 2
    mode: str = "clip"
    alpha: float = 0.05  # soft tier (monitored): the alpha-conformal box
    beta: float = 0.05  # alarm budget: P(a nominal episode alarms) <= beta
    policy_server: str | None = None  # use a running policy server instead of starting one
    rerun: list[str] = field(default_factory=lambda: ["save"])
    camera: bool = True  # the robot sends its rendered frames (recorded in rerun.rrd)
    cache_dir: Path | None = None
    quiet: bool = False
    # Shifted worlds (clients/shifts.py canonical texts): after the in-distribution runs, the nominal
    # expert and every source run again in each (PushT only). Empty: the demo as it always was.
    shifts: list[str] = field(default_factory=list)
    # The learned-policy demo (lab/demo_learned.py), PushT's default unless ``synthetic`` or sources are given:
    # the checkpoint (None: the shipped Diffusion), its calibration rollouts (recorded once, cached) and the
    # policy alarm's budget. With it, ``shifts`` are the test worlds (empty: its default world) and
    # ``episodes`` the test episodes per world.
    synthetic: bool = False
    checkpoint: str | None = None
    calibration_episodes: int = 100
    policy_beta: float = 0.1

    @property
    def calibration_seed(self) -> int:
        """The first seed of the policy's calibration rollouts: apart from every test seed (seed + i)."""
        from safecontract.lab.experiment.config import CALIBRATION_SEED_OFFSET

        return self.seed + CALIBRATION_SEED_OFFSET

    @property
    def learned(self) -> bool:
        """Whether this runs the learned-policy demo (PushT, no --synthetic, no sources or server named)."""
        return self.task == "pusht" and not self.synthetic and not self.profiles and not self.policy_server


def task_envelope(task: str) -> dict[str, Any]:
    """The hard envelope calibration may never exceed (PushT's workspace, ALOHA's MJCF joint limits)
    and the task's ``state_key``: its robot profile (clients/robot_profile.py)."""
    from safecontract.clients.robot_profile import robot_profile_for

    prof = robot_profile_for(task)
    return {"lower": prof["lower"], "upper": prof["upper"], "joint_names": prof["joint_names"],
            "source": prof["source"], "state_key": prof.get("state_key")}


def cache_dir(opts: DemoOptions) -> Path:
    if opts.cache_dir is not None:
        return Path(opts.cache_dir)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "safecontract"


def demonstrations(opts: DemoOptions, say: Callable[[str], None]) -> tuple[list[np.ndarray], Path, bool]:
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


def rerun_args(outputs: Sequence[str], out: Path) -> list[str]:
    """The proxy's --rerun options for the demo's outputs (save[=FILE], web, spawn, connect[=URL], off)."""
    extra: list[str] = []
    for item in outputs:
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
    return extra


def _rank(stack: Any, mode: str, episodes: list[dict[str, Any]], monitor_config: Any) -> dict[str, Any]:
    """POST /v1/monitors/select; {"error": why} when it refuses (e.g. too few of one outcome)."""
    body = {"episodes": episodes, "bootstrap": BOOTSTRAP, **({"config": monitor_config} if monitor_config else {})}
    try:
        return stack.request(mode, "POST", "/v1/monitors/select", body)
    except Exception as exc:  # noqa: BLE001 - a refused ranking is reported, the demo goes on
        return {"error": str(exc)}


def analyse_source(stack: Any, mode: str, run_dir: Path, episodes: int, monitor_config: Any) -> dict[str, Any]:
    """Ranking (whole episodes and their first PREFIX_STEPS steps) and trust numbers of one source's run."""
    from safecontract.lab.experiment.alarms import trust_summary
    from safecontract.lab.experiment.analysis import body_episodes, finished

    eps = finished(run_dir, episodes)
    entry: dict[str, Any] = {"trust": trust_summary(eps)}
    for key, prefix in (("selection", None), ("prefix_selection", PREFIX_STEPS)):
        ranked = _rank(stack, mode, body_episodes(eps, prefix), monitor_config)
        if "error" in ranked:
            entry["selection_error" if prefix is None else "prefix_error"] = ranked["error"]
        else:
            entry[key] = ranked
    return entry


@dataclass
class DemoLog:
    """What a demo prints (nothing when quiet) and how long each of its stages took (name -> seconds)."""

    quiet: bool = False
    timings: dict[str, float] = field(default_factory=dict)

    def say(self, msg: str = "") -> None:
        if not self.quiet:
            print(msg, flush=True)

    def lap(self, name: str, t0: float) -> None:
        """Record the stage NAME as having run since perf_counter() == t0."""
        self.timings[name] = round(time.perf_counter() - t0, 2)

    def closing(self, out: Path, wall_s: float) -> None:
        """The last lines: the recording, the stage timings, the total."""
        if (out / "rerun.rrd").exists():
            self.say(f"recording:  {out / 'rerun.rrd'}   (open with: rerun {out / 'rerun.rrd'})")
        self.say("timings: " + ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in self.timings.items()))
        self.say(f"demo finished in {wall_s:.0f} s")


def run_folder(opts: DemoOptions) -> Path:
    """The demo's run folder (--out, default runs/demo-TIMESTAMP), created, absolute."""
    out = Path(opts.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    return out


def calibrate_contract(stack: Any, opts: DemoOptions, episodes: list[np.ndarray], contract_name: str, out: Path,
                       say: Callable[[str], None]) -> tuple[dict[str, Any], Any]:
    """``POST /v1/contracts/NAME/calibrate`` from the demonstrations (msgpack-numpy: no giant JSON); writes
    contract.json and calibration.json, prints the report. Returns (the answer, the contract's monitor config:
    offline scoring must use the thresholds the proxy monitored with)."""
    from safecontract.lab.demos import calibration_payload
    from safecontract.proxy.contract.calibrate import CalibrationReport
    from safecontract.wire.msgpack_numpy import packb

    envelope = task_envelope(opts.task)
    body = packb(calibration_payload(opts.task, episodes, alpha=opts.alpha, beta=opts.beta, seed=0))
    answer = stack.request(opts.mode, "POST", f"/v1/contracts/{contract_name}/calibrate", body,
                           content_type="application/msgpack")
    (out / "contract.json").write_text(json.dumps(answer["contract"], indent=2))
    (out / "calibration.json").write_text(json.dumps(answer["report"], indent=2))
    say(f"\n== calibration (POST /v1/contracts/{contract_name}/calibrate; envelope: {envelope['source']}; "
        f"state_key: {envelope['state_key']}) ==")
    say(CalibrationReport.from_dict(answer["report"]).format_table())
    return answer, (answer["contract"].get("metadata") or {}).get("monitors")


def run_demo(opts: DemoOptions) -> int:
    """The demo: the learned-policy flow (lab/demo_learned.py) when ``opts.learned``, else the synthetic one."""
    if opts.learned:
        from safecontract.lab.demo_learned import run_learned_demo

        return run_learned_demo(opts)
    return run_sources_demo(opts)


def run_sources_demo(opts: DemoOptions) -> int:
    """Failure sources (synthetic profiles, or the ones given) ranked per source (module docstring)."""
    from safecontract.clients.runfolder import summarize
    from safecontract.clients.runner import RunConfig, run
    from safecontract.lab.demo_summary import format_demo_summary, short_error, signature
    from safecontract.lab.demos import EXPERTS, min_alarm_episodes
    from safecontract.lab.experiment.alarms import trust_summary
    from safecontract.lab.experiment.analysis import finished
    from safecontract.lab.heatmap import write_auroc_heatmap
    from safecontract.lab.stack import LocalStack, ProxySpec
    from safecontract.proxy.selection.ranking import format_ranking_table

    t_start = time.perf_counter()
    out = run_folder(opts)
    log = DemoLog(opts.quiet)
    say, lap, timings = log.say, log.lap, log.timings
    contract_name = f"{opts.task}-demo"
    sources: Sources = resolve_sources(opts.task, [opts.policy_server] if opts.policy_server else opts.profiles)
    say(f"SafeContract demo ({opts.task}) -> {out}")
    say(sources.headline())
    for spec in sources.specs:
        say(f"  {spec:<40} {sources.descriptions.get(spec, '')}")

    # 1. demonstrations
    t0 = time.perf_counter()
    episodes, demo_path, cached = demonstrations(opts, say)
    lap("demonstrations_s", t0)
    say(f"demonstrations: {len(episodes)} episodes, {sum(len(e) for e in episodes):,} frames "
        f"({'cached' if cached else 'recorded'}: {demo_path})")
    if len(episodes) < min_alarm_episodes(opts.beta):
        say(f"WARNING: {len(episodes)} demonstrations are fewer than the {min_alarm_episodes(opts.beta)} episodes "
            f"the alarm guarantee at beta={opts.beta:g} needs; raise --demos")

    # 2. services: the policy server hosts its policies in `workers` processes (one core each)
    t0 = time.perf_counter()
    nominal = EXPERTS.get(opts.task) if opts.nominal_episodes > 0 and not opts.policy_server else None
    nominal = None if nominal in sources.specs else nominal
    proxies = {opts.mode: ProxySpec(mode=opts.mode, contract=contract_name,
                                    extra_args=tuple(rerun_args(opts.rerun, out)))}
    if opts.policy_server:
        stack = LocalStack(out, upstream=opts.policy_server, proxies=proxies)
    else:
        stack = LocalStack(out, policies=[*sources.specs, *([nominal] if nominal else [])], proxies=proxies,
                           policy_args=("--processes", str(opts.workers)) if opts.workers > 1 else ())
    results: dict[str, Any] = {"options": json_safe(asdict(opts)), "prefix_steps": PREFIX_STEPS,
                               "sources": {"kind": sources.kind, "headline": sources.headline(),
                                           "descriptions": sources.descriptions},
                               "profiles": {}}
    # One pool of robot processes for every source (spawned: this process holds websocket threads):
    # each run would otherwise start, and import gym, the env and the client in, its own.
    robot_pool = ProcessPoolExecutor(max_workers=opts.workers, mp_context=mp.get_context("spawn"))
    with stack, robot_pool as robots:
        lap("services_start_s", t0)
        say(f"policy server: {stack.upstream}   proxy: {stack.api(opts.mode)} (mode {opts.mode})   "
            f"logs: {stack.log_dir}")
        if any(r.partition("=")[0] == "web" for r in opts.rerun):
            web = _viewer_url(stack.log_dir / f"proxy-{opts.mode}.log")
            say(f"live Rerun viewer: {web or 'see ' + str(stack.log_dir / f'proxy-{opts.mode}.log')}")

        # 3. calibrate through the proxy's REST endpoint
        t0 = time.perf_counter()
        answer, monitor_config = calibrate_contract(stack, opts, episodes, contract_name, out, say)
        results["alarm"] = answer["contract"].get("alarm")
        lap("calibration_s", t0)

        # 4. episodes through the proxy (the nominal expert first: the trust reference);
        # 5. rankings and trust numbers per source
        t_runs = time.perf_counter()

        def episodes_of(spec: str, n: int, label: str) -> tuple[Path, dict[str, Any]]:
            run_dir = out / "episodes" / _slug(spec)
            say(f"\n== {spec}{label}: {n} episodes through the proxy ==")
            cfg = RunConfig(task=opts.task, server=stack.robot_url(spec, proxy=opts.mode), episodes=n,
                            seed=opts.seed, out=str(run_dir), proxy_api=stack.api(opts.mode), workers=opts.workers,
                            proxy_token=stack.token, camera=opts.camera)
            return run_dir, summarize(run(cfg, progress=not opts.quiet, executor=robots))

        if nominal:
            t0 = time.perf_counter()
            run_dir, summary = episodes_of(nominal, opts.nominal_episodes, " (nominal: the expert alone)")
            results["nominal"] = {"spec": nominal, "run_dir": str(run_dir), "summary": summary,
                                  "trust": trust_summary(finished(run_dir, opts.nominal_episodes)),
                                  "wall_s": round(time.perf_counter() - t0, 2)}
        for spec in sources.specs:
            t0 = time.perf_counter()
            run_dir, summary = episodes_of(spec, opts.episodes, "")
            entry: dict[str, Any] = {"run_dir": str(run_dir), "summary": summary,
                                     "description": sources.descriptions.get(spec, "")}
            entry.update(analyse_source(stack, opts.mode, run_dir, opts.episodes, monitor_config))
            entry["wall_s"] = round(time.perf_counter() - t0, 2)
            results["profiles"][spec] = entry
        lap("episodes_and_ranking_s", t_runs)
        if opts.shifts:
            t0 = time.perf_counter()
            results["shifts"] = _shifted_worlds(opts, stack, robots, [*([nominal] if nominal else []),
                                                                       *sources.specs], nominal, out, say)
            lap("shifted_worlds_s", t0)
        sessions = stack.request(opts.mode, "GET", "/v1/sessions")
        results["sessions"] = len(sessions.get("sessions", sessions)) if isinstance(sessions, dict) else len(sessions)
        t0 = time.perf_counter()
    lap("services_stop_s", t0)

    rows = [(spec, e.get("selection") or {"error": short_error(e.get("selection_error"))})
            for spec, e in results["profiles"].items()]
    # Outline each source's signature (the best length-normalised monitor under the length confound).
    best = {spec: sig[0] for spec, sel in rows if "error" not in sel and (sig := signature(sel)) is not None}
    heatmap = write_auroc_heatmap(rows, out / "fig_auroc_heatmap.png", best=best,
                                  title=f"Monitor AUROC per failure source ({sources.kind} sources, {opts.task})")
    results["heatmap"] = str(heatmap)
    results["timings"] = timings
    results["wall_s"] = round(time.perf_counter() - t_start, 2)
    (out / "summary.json").write_text(json.dumps(json_safe(results), indent=2))
    say(format_demo_summary(results, format_ranking_table))
    if results.get("shifts"):
        say(format_shift_summary(results))
    say(f"\nrun folder: {out}")
    say(f"heat map:   {heatmap}")
    log.closing(out, results["wall_s"])
    return 0


def _shifted_worlds(opts: DemoOptions, stack: Any, robots: ProcessPoolExecutor, specs: list[str], nominal: str | None,
                    out: Path, say: Callable[[str], None]) -> dict[str, Any]:
    """Every spec in every shifted world (same seeds, same proxy; only the robot's world changes):
    success and trust numbers per world, into ``out/episodes/shift-KIND=VALUE/<spec>``."""
    from safecontract.clients.runfolder import summarize
    from safecontract.clients.runner import RunConfig, run
    from safecontract.clients.shifts import parse_shifts
    from safecontract.lab.experiment.alarms import trust_summary
    from safecontract.lab.experiment.analysis import finished

    worlds: dict[str, Any] = {}
    for world in parse_shifts(opts.shifts):
        entry: dict[str, Any] = {}
        for spec in specs:
            n = opts.nominal_episodes if spec == nominal else opts.episodes
            run_dir = out / "episodes" / world.slug / _slug(spec)
            say(f"\n== {spec} in the shifted world {world}: {n} episodes through the proxy ==")
            cfg = RunConfig(task=opts.task, server=stack.robot_url(spec, proxy=opts.mode), episodes=n,
                            seed=opts.seed, out=str(run_dir), proxy_api=stack.api(opts.mode), workers=opts.workers,
                            proxy_token=stack.token, camera=opts.camera, task_kwargs={"shift": str(world)})
            summary = summarize(run(cfg, progress=not opts.quiet, executor=robots))
            entry[spec] = {"run_dir": str(run_dir), "summary": summary, "nominal": spec == nominal,
                           "trust": trust_summary(finished(run_dir, n))}
        worlds[str(world)] = entry
    return worlds


def format_shift_summary(results: dict[str, Any]) -> str:
    """Lines of the demo's shifted worlds: success in the world against in distribution, per source."""
    lines = ["", "== shifted worlds (success there / in distribution; failures alarmed there) =="]
    for world, entry in (results.get("shifts") or {}).items():
        lines.append(f"  {world}")
        for spec, e in entry.items():
            ref = (results.get("nominal") or {}) if e.get("nominal") else results["profiles"].get(spec, {})
            ind = ref.get("summary") or {}
            det = (e.get("trust") or {}).get("detection_on_failures") or {}
            alarmed = f"{det['k']}/{det['n']}" if det.get("n") else "-"
            s = e["summary"]
            lines.append(f"    {spec:<40} {s.get('successes', 0)}/{s.get('episodes', 0)}  "
                         f"(in distribution {ind.get('successes', '-')}/{ind.get('episodes', '-')}; "
                         f"failures alarmed {alarmed})")
    return "\n".join(lines)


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


__all__: Sequence[str] = ("DEFAULT_EPISODES", "DEFAULT_NOMINAL_EPISODES", "DEFAULT_PROFILES", "PREFIX_STEPS",
                          "TASK_PROFILES", "DemoOptions", "analyse_source", "format_shift_summary", "run_demo",
                          "task_envelope")
