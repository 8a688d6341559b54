"""`safecontract demo` on a learned policy (the default for PushT): does the proxy warn before it fails?

The shipped LeRobot Diffusion (``data/checkpoints/pusht/diffusion_s4-010000``, or ``--checkpoint``) runs through
the proxy in its own world and in each shifted world (``--shift``, default ``block_scale=1.4``: the T 1.4× its
size, where the policy always fails), with the alarm calibrated on the policy's own rollouts:

1. expert demonstrations (cached) calibrate the contract through ``POST /v1/contracts/NAME/calibrate``, as in
   the synthetic demo (``lab/demo.py``);
2. the task's expert alone runs first: the trust reference (steps modified, alarms on its successes);
3. the policy's *calibration rollouts*, in its own world on seeds of their own (``seed`` +
   ``CALIBRATION_SEED_OFFSET``, never a test seed), are recorded once through the proxy and cached
   (``CACHE/policy-rollouts/<key>``: a run folder, resumed if interrupted; the key covers the checkpoint's
   bytes, the demonstrations, the contract's settings and the mode);
4. ``POST /v1/contracts/NAME/calibrate-policy`` calibrates the policy alarm on them (every monitor's threshold a
   conformal quantile of the successes' per-episode maxima at ``policy_beta``, or of all the rollouts when the
   successes are too few, and says so; the fitted families cross-fitted); the proxy serves the new contract
   version to every new session, so the alarm the robots hear from then on is the policy's own;
5. test episodes, in distribution and in each shifted world, on one shared set of seeds (``seed`` + i);
6. the detection table, scored as the literature scores (``lab/experiment/detection.score_rollouts``: TPR on the
   shifted world's failures, FPR on in-distribution successes, balanced accuracy, median lead, the length-only
   baseline), beside what the proxy's live alarm did in the same episodes (``safety.alarms`` of each record).

Nothing about the shift reaches the policy server or the proxy: only the robot's world changes.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

from safecontract.lab.demo import (
    DemoLog,
    DemoOptions,
    cache_dir,
    calibrate_contract,
    demonstrations,
    rerun_args,
    run_folder,
)
from safecontract.lab.demo_summary import rate_text
from safecontract.wire.json_safe import json_safe

#: The shipped checkpoint the demo runs by default (data/checkpoints/pusht/README.md says how it was trained).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "data" / "checkpoints" / "pusht" / "diffusion_s4-010000"
#: The shifted world the demo runs by default: the policy fails there every time, the scripted expert too.
DEFAULT_SHIFT = "block_scale=1.4"
#: Test episodes per world (in distribution and each shift): ~2 s each for the Diffusion at 2 workers.
DEFAULT_TEST_EPISODES = 24
#: Calibration rollouts (recorded once, cached): the Diffusion succeeds in ~20 % of its own world, so ~20
#: successes, enough for the policy alarm's beta = 0.1 on successes alone.
DEFAULT_CALIBRATION_EPISODES = 100
#: The policy alarm's budget: P(a new successful in-distribution episode alarms) <= POLICY_BETA.
DEFAULT_POLICY_BETA = 0.1
#: The metric that raises the policy alarm (the strongest signal of docs/results/failure-prediction/).
ALARM_MONITOR = "dynamics_residual"
#: Entries the table always shows beside each world's best (when they were scored).
SHOWN = ("dynamics_residual", "observation_novelty", "observation_novelty|dynamics_residual")


def checkpoint_fingerprint(folder: Path) -> str:
    """sha256 of the checkpoint's files (names and bytes, sorted): what a cache key of its rollouts names."""
    h = hashlib.sha256()
    for p in sorted(folder.iterdir()):
        if p.is_file():
            h.update(p.name.encode() + b"\0")
            with p.open("rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
    return h.hexdigest()


def rollout_cache(opts: DemoOptions, checkpoint: Path) -> Path:
    """Where the policy's calibration rollouts are cached: one run folder per (checkpoint bytes, task, seeds,
    count, demonstrations, contract settings, mode)."""
    key = {"checkpoint": checkpoint_fingerprint(checkpoint), "task": opts.task, "seed": opts.calibration_seed,
           "demos": [opts.demo_episodes, opts.demo_seed], "alpha": opts.alpha, "beta": opts.beta, "mode": opts.mode}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir(opts) / "policy-rollouts" / f"{opts.task}-{checkpoint.name}-{digest}"


def policy_body(run_dir: Path, n: int, policy: str, beta: float, monitor: str = ALARM_MONITOR) -> dict[str, Any]:
    """The ``calibrate-policy`` body from the first N rollouts of a run folder (their chunk records)."""
    from safecontract.clients.runfolder import policy_episode
    from safecontract.lab.experiment.analysis import finished
    from safecontract.lab.experiment.detection import observation_keys

    eps = finished(run_dir, n)
    keys = observation_keys([a for _, a in eps])
    episodes = [e for r, a in eps if (e := policy_episode(a, bool(r["success"]), keys)) is not None]
    return {"policy": policy, "episodes": episodes, "beta": beta, "monitor": monitor, "observation_keys": keys}


def live_alarms(eps: Sequence[tuple[dict[str, Any], Any]]) -> dict[str, Any]:
    """What the proxy's own alarm did in these episodes (each record's ``safety``): alarmed successes and
    failures, and the steps from the first alarm to the end of each alarmed failure."""
    from safecontract.lab.experiment.alarms import trust_summary

    t = trust_summary(eps)
    return {"successes": t["false_alarms_on_successes"], "failures": t["detection_on_failures"],
            "lead_steps": t["lead_time_steps"]}


def run_learned_demo(opts: DemoOptions) -> int:
    """The learned-policy demo (module docstring); returns the exit code."""
    from safecontract.clients.runfolder import read_index, summarize
    from safecontract.clients.runner import RunConfig, run
    from safecontract.clients.shifts import parse_shifts
    from safecontract.lab.demos import EXPERTS
    from safecontract.lab.experiment.alarms import trust_summary
    from safecontract.lab.experiment.analysis import finished
    from safecontract.lab.experiment.detection import score_rollouts
    from safecontract.lab.stack import LocalStack, ProxySpec
    from safecontract.proxy.monitors.config import MonitorConfig

    t_start = time.perf_counter()
    out = run_folder(opts)
    log = DemoLog(opts.quiet)
    say, lap, timings = log.say, log.lap, log.timings
    checkpoint = Path(opts.checkpoint or DEFAULT_CHECKPOINT).expanduser().resolve()
    worlds = parse_shifts(opts.shifts or [DEFAULT_SHIFT], opts.task)
    n_test, n_cal = opts.episodes, opts.calibration_episodes
    contract_name = f"{opts.task}-demo"
    expert = EXPERTS[opts.task]
    say(f"SafeContract demo ({opts.task}, learned policy) -> {out}")
    say(f"policy: {checkpoint.name} (LeRobot checkpoint {checkpoint}); worlds: in distribution, "
        + ", ".join(map(str, worlds)) + f"; the nominal reference: {expert} (scripted)")

    t0 = time.perf_counter()
    demos, demo_path, cached = demonstrations(opts, say)
    lap("demonstrations_s", t0)
    say(f"demonstrations: {len(demos)} episodes ({'cached' if cached else 'recorded'}: {demo_path})")

    t0 = time.perf_counter()
    spec = str(checkpoint)
    proxies = {opts.mode: ProxySpec(mode=opts.mode, contract=contract_name,
                                    extra_args=tuple(rerun_args(opts.rerun, out)))}
    stack = LocalStack(out, policies=[spec, expert], proxies=proxies,
                       policy_args=("--processes", str(opts.workers)) if opts.workers > 1 else ())
    results: dict[str, Any] = {"options": json_safe(asdict(opts)), "flow": "learned", "checkpoint": spec,
                               "worlds": [str(w) for w in worlds]}
    robot_pool = ProcessPoolExecutor(max_workers=opts.workers, mp_context=mp.get_context("spawn"))
    with stack, robot_pool as robots:
        lap("services_start_s", t0)
        say(f"policy server: {stack.upstream}   proxy: {stack.api(opts.mode)} (mode {opts.mode})   "
            f"logs: {stack.log_dir}")

        t0 = time.perf_counter()
        answer, monitor_config = calibrate_contract(stack, opts, demos, contract_name, out, say)
        results["alarm"] = answer["contract"].get("alarm")
        lap("calibration_s", t0)

        def episodes_of(policy: str, n: int, seed: int, run_dir: Path, label: str,
                        shift: str | None = None) -> list[tuple[dict[str, Any], Any]]:
            say(f"\n== {label}: {n} episodes through the proxy (seeds {seed}..{seed + n - 1}) ==")
            cfg = RunConfig(task=opts.task, server=stack.robot_url(policy, proxy=opts.mode), episodes=n, seed=seed,
                            out=str(run_dir), proxy_api=stack.api(opts.mode), workers=opts.workers,
                            proxy_token=stack.token, camera=opts.camera,
                            task_kwargs={"shift": shift} if shift else {})
            summary = summarize(run(cfg, progress=not opts.quiet, executor=robots))
            say(f"   {summary['successes']}/{summary['episodes']} succeeded")
            return finished(run_dir, n)

        # the nominal reference: the scripted expert alone, with the demonstration-calibrated alarm
        if opts.nominal_episodes > 0:
            t0 = time.perf_counter()
            eps = episodes_of(expert, opts.nominal_episodes, opts.seed, out / "episodes" / expert,
                              f"{expert} (nominal: the expert alone)")
            results["nominal"] = {"spec": expert, "trust": trust_summary(eps), "episodes": len(eps),
                                  "successes": sum(bool(r["success"]) for r, _ in eps)}
            lap("nominal_s", t0)

        # the policy's calibration rollouts: recorded once, cached
        t0 = time.perf_counter()
        cal_dir = rollout_cache(opts, checkpoint)
        have = sum(1 for i, r in read_index(cal_dir).items() if i < n_cal and not r.get("error")) \
            if cal_dir.exists() else 0
        if have >= n_cal:
            say(f"\ncalibration rollouts: {n_cal} of {checkpoint.name} in its own world (cached: {cal_dir})")
        else:
            say(f"\nrecording {n_cal} calibration rollouts of {checkpoint.name} in its own world (once; cached in "
                f"{cal_dir}; {have} there already)")
            episodes_of(spec, n_cal, opts.calibration_seed, cal_dir, f"{checkpoint.name} calibration rollouts")
        cal_eps = finished(cal_dir, n_cal)
        results["calibration_rollouts"] = {"run_dir": str(cal_dir), "episodes": len(cal_eps), "cached": have >= n_cal,
                                           "successes": sum(bool(r["success"]) for r, _ in cal_eps),
                                           "seeds": [opts.calibration_seed, opts.calibration_seed + n_cal - 1]}
        lap("calibration_rollouts_s", t0)

        # the policy alarm, calibrated through the proxy's REST API on those rollouts
        t0 = time.perf_counter()
        served = {str(r.get("server_policy")) for r, _ in cal_eps}
        body = policy_body(cal_dir, n_cal, policy=served.pop() if len(served) == 1 else checkpoint.name,
                           beta=opts.policy_beta)
        got = stack.request(opts.mode, "POST", f"/v1/contracts/{contract_name}/calibrate-policy", body,
                            timeout_s=600.0)
        results["policy_alarm"] = {k: got["alarm"].get(k) for k in
                                   ("monitor", "threshold", "beta", "calibrated_on", "n_episodes", "n_successes",
                                    "guarantee", "warnings", "policy") if k in got["alarm"]}
        results["policy_alarm"]["contract_version"] = got["version"]
        (out / "contract.json").write_text(json.dumps(got["contract"], indent=2))
        lap("policy_alarm_s", t0)
        say(_policy_alarm_lines(contract_name, got))

        # test episodes: in distribution, then every shifted world, on the same seeds
        t0 = time.perf_counter()
        test = episodes_of(spec, n_test, opts.seed, out / "episodes" / checkpoint.name / "in-distribution",
                           f"{checkpoint.name} in distribution")
        shifted = {str(w): episodes_of(spec, n_test, opts.seed, out / "episodes" / checkpoint.name / w.slug,
                                       f"{checkpoint.name} in the shifted world {w}", shift=str(w)) for w in worlds}
        lap("test_episodes_s", t0)
        results["live"] = {"in_distribution": live_alarms(test), **{w: live_alarms(e) for w, e in shifted.items()}}
        results["success"] = {"in_distribution": [sum(bool(r["success"]) for r, _ in test), len(test)],
                              **{w: [sum(bool(r["success"]) for r, _ in e), len(e)] for w, e in shifted.items()}}
        results["trust"] = trust_summary(test)
        t0 = time.perf_counter()
    lap("services_stop_s", t0)

    # the detection table, offline from the same records (the proxy's own scoring protocol)
    t0 = time.perf_counter()
    config = MonitorConfig.from_dict(monitor_config) if monitor_config else MonitorConfig()
    results["detection"] = score_rollouts(cal_eps, test, shifted, got["contract"], config, beta=opts.policy_beta,
                                          seed=0, seeds={"calibration": results["calibration_rollouts"]["seeds"],
                                                         "test": [opts.seed, opts.seed + n_test - 1]})
    lap("detection_scoring_s", t0)
    results["timings"] = timings
    results["wall_s"] = round(time.perf_counter() - t_start, 2)
    (out / "summary.json").write_text(json.dumps(json_safe(results), indent=2))
    say(format_learned_summary(results))
    say(f"\nrun folder: {out}")
    log.closing(out, results["wall_s"])
    return 0


def _policy_alarm_lines(contract_name: str, got: Mapping[str, Any]) -> str:
    a = got["alarm"]
    threshold = a.get("threshold")
    cut = f"> {threshold:.4g}" if threshold is not None else "never alarms (infinite threshold: too few rollouts)"
    lines = [f"\n== policy alarm (POST /v1/contracts/{contract_name}/calibrate-policy -> version {got['version']}) ==",
             (f"  {a.get('monitor')} {cut}; thresholds rest on {a.get('calibrated_on')} (n = {a.get('n_episodes')}, "
              f"{a.get('n_successes')} successes); P(a new successful episode alarms) <= "
              f"{_num(a.get('guarantee'), '.3f')} at beta = {a.get('beta'):g}")]
    lines += [f"  warning: {w}" for w in a.get("warnings") or ()]
    return "\n".join(lines)


def _num(x: Any, fmt: str = ".2f") -> str:
    return "–" if x is None else format(x, fmt)


def _with_ci(x: float | None, ci: Sequence[float] | None) -> str:
    return _num(x) + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def finding_lines(det: Mapping[str, Any], monitor: str = ALARM_MONITOR) -> list[str]:
    """The finding, per shifted world: the policy alarm's monitor warns of the shift's failures only where the
    statistics say so, i.e. where its TPR's Wilson interval lies above its FPR's on in-distribution successes (and
    both sides have episodes); otherwise it says the sample cannot tell."""
    if "error" in det or not det.get("shifts"):
        return []
    lines = ["", "== finding =="]
    n_succ = int((det.get("in_distribution") or {}).get("successes") or 0)
    for world, wd in det["shifts"].items():
        m = (wd.get("monitors") or {}).get(monitor)
        if not m or m.get("tpr_shift_ci") is None or m.get("fpr_id_ci") is None:
            lines.append(f"  {world}: not enough episodes to say (a side without failures or successes)")
            continue
        tpr_lo, fpr_hi = m["tpr_shift_ci"][0], m["fpr_id_ci"][1]
        said = (f"{monitor} alarmed on {m['alarmed_failures']}/{m['failures']} of its failures (TPR "
                f"{_with_ci(m['tpr_shift'], m['tpr_shift_ci'])}), median {_num(m.get('lead_steps_median'), '.0f')} "
                f"steps before the episode ended, and on {round(m['fpr_id'] * n_succ)}/{n_succ} in-distribution "
                f"successes (FPR {_with_ci(m['fpr_id'], m['fpr_id_ci'])}); length alone: balanced accuracy "
                f"{_num(wd.get('length_only_balanced_accuracy'))}")
        if tpr_lo > fpr_hi:
            lines.append(f"  {world}: the proxy warns before this shift's failures. {said}")
        else:
            lines.append(f"  {world}: not told apart at this sample size (the intervals overlap). {said}")
    return lines


def format_learned_summary(results: Mapping[str, Any]) -> str:
    """The learned demo's closing lines: success per world, the detection table, the live alarm, trust."""
    det = results.get("detection") or {}
    succ = results.get("success") or {}
    lines = ["", "== success (policy) ==",
             "  " + "; ".join(f"{w}: {k}/{n}" for w, (k, n) in succ.items())]
    if "error" in det:
        lines += ["", f"== detection: not scored ({det['error']}) =="]
    else:
        cal = det.get("calibration") or {}
        lines += ["", (f"== detection (thresholds from {cal.get('n_episodes')} calibration rollouts' "
                      f"{det.get('calibrated_on')}, beta = {det.get('beta')}; balanced accuracy = mean of TPR on the "
                      "shifted world's failures and 1 - FPR on in-distribution successes) ==")]
        for w in det.get("warnings") or ():
            lines.append(f"  warning: {w}")
        ind = det.get("in_distribution") or {}
        lines.append(f"  TPR over each shifted world's failures, FPR over the {ind.get('successes')} in-distribution "
                     "test successes (Wilson 95 %); lead: median steps from the alarm to the episode's end")
        head = (f"  {'world':<18} {'entry':<48} {'bal.acc':>7} {'TPR shift':>9}  {'FPR id [95% CI]':<18} "
                f"{'lead':>5}")
        lines.append(head)
        for world, wd in (det.get("shifts") or {}).items():
            mons = wd.get("monitors") or {}
            tags: dict[str, list[str]] = {n: [] for n in SHOWN if n in mons}
            for key in ("best", "best_early"):
                if wd.get(key) in mons:
                    tags.setdefault(wd[key], []).append(key.replace("_", " "))
            for name, tag in tags.items():
                m = mons[name]
                label = name + (f"  <- {', '.join(tag)}" if tag else "")
                lines.append(f"  {world:<18} {label:<48} {_num(m.get('balanced_accuracy')):>7} "
                             f"{_num(m.get('tpr_shift')):>9}  {_with_ci(m.get('fpr_id'), m.get('fpr_id_ci')):<18} "
                             f"{_num(m.get('lead_steps_median'), '.0f'):>5}")
            lines.append(f"  {world:<18} {'length-only alarm (the baseline)':<48} "
                         f"{_num(wd.get('length_only_balanced_accuracy')):>7}")
        res = (ind.get("monitors") or {}).get(ALARM_MONITOR) or {}
        if res:
            lines.append(f"  in distribution: {ALARM_MONITOR} alarms on {_num(res.get('fpr_id'))} of successes and "
                         f"{_num(res.get('tpr_id'))} of failures (the policy's own time-outs)")
    lines += finding_lines(det)
    live = results.get("live") or {}
    lines += ["", "== the proxy's live alarm in the same episodes (the policy alarm, calibrated above) =="]
    for world, e in live.items():
        lead = (e.get("lead_steps") or {}).get("median")
        lines.append(f"  {world:<18} failures alarmed {rate_text(e.get('failures'))}; successes alarmed "
                     f"{rate_text(e.get('successes'))}; median lead {_num(lead, '.0f')} steps")
    nominal = results.get("nominal")
    if nominal:
        t = nominal["trust"]
        lines += ["", f"== trust: {nominal['spec']} alone ({nominal['successes']}/{nominal['episodes']} succeeded) ==",
                  (f"  steps modified {t['steps_modified']}/{t['executed_steps']}; alarms on successes "
                  f"{rate_text(t['false_alarms_on_successes'])} (the demonstration-calibrated alarm)")]
    t = results.get("trust")
    if t:
        lines.append(f"  the policy in distribution: steps modified {t['steps_modified']}/{t['executed_steps']}")
    return "\n".join(lines)


__all__: Sequence[str] = ("ALARM_MONITOR", "DEFAULT_CALIBRATION_EPISODES", "DEFAULT_CHECKPOINT", "DEFAULT_POLICY_BETA",
                          "DEFAULT_SHIFT", "DEFAULT_TEST_EPISODES", "checkpoint_fingerprint", "finding_lines",
                          "format_learned_summary",
                          "live_alarms", "policy_body", "rollout_cache", "run_learned_demo")
