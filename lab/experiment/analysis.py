"""The experiment's analysis: pure (reads run folders, no services), so a folder can be re-analysed.

Per (policy, condition) ``condition_summary`` (success with Wilson CIs, violations, holds, alarms,
jerk RMS and stall steps of the executed actions) and ``alarms.trust_summary`` (steps modified,
false alarms on successes, detection on failures, lead times, from the episode records); per policy
Fisher's exact p against ``none``, the monitor ranking of ``select_monitors`` on the ``none`` runs'
raw actions (also on fixed prefixes k = 25, 50, 100 steps, which cannot see the episode's length),
and ``alarms.replay_alarms`` of every condition. Numbers are rounded to 6 d.p.; non-finite -> None.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.lab.demos import EXPERTS
from safecontract.lab.experiment.alarms import replay_alarms, trust_summary
from safecontract.lab.experiment.config import (
    CONDITIONS,
    DEMO_SEED_OFFSET,
    SELECTION_ALPHA,
    SHIFT_CONDITION,
    ExperimentConfig,
    policy_label,
)

Episodes = list[tuple[dict[str, Any], dict[str, np.ndarray]]]


def monitor_config_for(contract: dict[str, Any], demos: Sequence[np.ndarray]) -> Any:
    """Monitor thresholds for the offline analysis: the contract's stored ones, else derived from the demos
    in their own units (guard.monitor_config_from_demos), never the library defaults (px-sized for ALOHA)."""
    from safecontract.proxy.contract.model import Contract
    from safecontract.proxy.guard import monitor_config_from_demos
    from safecontract.proxy.monitors.action_stream import MonitorConfig

    c = Contract.from_dict(contract)
    if "monitors" in c.metadata:
        return MonitorConfig.from_dict(c.metadata["monitors"])
    return monitor_config_from_demos(demos, c)


def finished(run_dir: Path, episodes: int) -> list[tuple[dict[str, Any], dict[str, np.ndarray]]]:
    """(record, arrays) of episodes 0..episodes-1 that ended without an infrastructure error."""
    from safecontract.clients.runfolder import load_episode, read_index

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


def condition_summary(eps: Episodes, config: Any, errors: int) -> dict[str, Any]:
    """Success, violations, holds, alarms, jerk RMS and stall steps of one (policy, condition) run.

    Jerk RMS and stall steps are computed on the EXECUTED actions (what the robot did under enforcement).
    """
    from safecontract.proxy.monitors.action_stream import episode_metrics
    from safecontract.proxy.selection.stats import wilson_ci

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


def sample_cost(eps: Episodes) -> dict[str, Any] | None:
    """Sample dispersion's cost over one cell's episodes (their npz ``sample_*`` arrays, clients/episode.py):
    chunks with samples, extra inferences per chunk, missing samples per chunk, the median over chunks of the
    time the robot's answer waited for the extra samples (ms); None when no episode carries samples."""
    inferences, received, wait, n = [], [], [], 0
    for _rec, arrs in eps:
        if "sample_actions" not in arrs:
            continue
        n = max(n, int(np.asarray(arrs["sample_actions"]).shape[1]))
        have = np.isfinite(np.asarray(arrs["sample_extra_wait_ms"], dtype=np.float64))
        inferences.append(np.asarray(arrs["sample_extra_inferences"], dtype=np.float64)[have])
        received.append(np.asarray(arrs["sample_received"], dtype=np.float64)[have])
        wait.append(np.asarray(arrs["sample_extra_wait_ms"], dtype=np.float64)[have])
    chunks = int(sum(x.size for x in wait))
    if not chunks:
        return None
    return {"n": n, "chunks": chunks,
            "extra_inferences_per_chunk": _r(float(np.concatenate(inferences).mean())),
            "missing_per_chunk": _r(float(n - np.concatenate(received).mean())),
            "extra_wait_ms_median": _r(float(np.median(np.concatenate(wait))))}


def rank_monitors(episodes: list[dict[str, Any]], config: Any, resamples: int, seed: int,
                  alpha: float) -> dict[str, Any]:
    """select_monitors on (success, actions) episodes; {'error': why} when it refuses (too few per class)."""
    from safecontract.proxy.selection.ranking import select_monitors

    if not episodes:
        return {"error": "no finished episodes"}
    body = {"episodes": episodes, "config": config.to_dict(), "alpha": alpha,
            "bootstrap": {"resamples": resamples, "seed": seed}}
    try:
        res = select_monitors(body)
    except ValueError as exc:
        return {"error": str(exc)}
    res.pop("settings", None)  # the experiment records its settings once
    return round_tree(res)


def round_tree(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: round_tree(v) for k, v in x.items()}
    if isinstance(x, list):
        return [round_tree(v) for v in x]
    if isinstance(x, float):
        return _r(x)
    return x


def body_episodes(eps: Episodes, prefix: int | None = None) -> list[dict[str, Any]]:
    """select_monitors episodes of the raw actions, as chunk records where the run folder has the chunk
    boundaries (``runfolder.select_episode``); the first ``prefix`` steps, and only episodes still running
    at ``prefix``, when given."""
    from safecontract.clients.runfolder import select_episode

    out = []
    for rec, arrs in eps:
        if prefix is not None and np.asarray(arrs["raw_actions"]).shape[0] < prefix:
            continue  # ended before k: not "still running at k"
        episode = select_episode(arrs, bool(rec["success"]), prefix=prefix)
        if episode is not None:
            out.append(episode)
    return out


def analyze_experiment(out: Path, cfg: ExperimentConfig, folders: dict[str, str], contract: dict[str, Any],
                       demos: Sequence[np.ndarray]) -> dict[str, Any]:
    """results.json's body (no timings) from the run folders under `out`."""
    from safecontract.clients.runfolder import read_index
    from safecontract.proxy.monitors.action_stream import (
        ALL_METRICS,
        BASELINE_METRICS,
        CORRECTED_METRICS,
        PAPER_METRICS,
    )
    from safecontract.proxy.monitors.base import metric_names
    from safecontract.proxy.monitors.sample_dispersion import SampleDispersion
    from safecontract.proxy.selection.stats import fisher_exact_p

    config = monitor_config_for(contract, demos)
    policies: dict[str, Any] = {}
    for spec in cfg.policies:
        conds: dict[str, Any] = {}
        none_eps: list[Any] = []
        per_cond_eps: dict[str, Any] = {}
        for cond in cfg.conditions:
            run_dir = out / folders[spec] / cond
            eps = finished(run_dir, cfg.episodes)
            index = read_index(run_dir)
            errors = sum(1 for i in range(cfg.episodes) if (index.get(i) or {}).get("error"))
            missing = sum(1 for i in range(cfg.episodes) if i not in index)
            summ = condition_summary(eps, config, errors)
            summ["trust"] = trust_summary(eps)
            summ["missing"] = missing
            summ["folder"] = f"{folders[spec]}/{cond}"
            if cfg.samples > 1:
                summ["samples"] = sample_cost(eps)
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
        ranking = rank_monitors(body_episodes(none_eps), config, cfg.resamples, cfg.seed, SELECTION_ALPHA)
        prefixes = {str(k): rank_monitors(body_episodes(none_eps, k), config, cfg.resamples, cfg.seed, SELECTION_ALPHA)
                    for k in cfg.prefixes}
        for k, sel in prefixes.items():
            sel["n_running"] = sum(1 for r, a in none_eps if np.asarray(a["raw_actions"]).shape[0] >= int(k))
        entry: dict[str, Any] = {
            "label": policy_label(spec), "folder": folders[spec], "nominal": spec == EXPERTS.get(cfg.task),
            "conditions": conds,
            "selection": ranking, "prefix_selection": prefixes,
            "alarms": {cond: replay_alarms(per_cond_eps[cond], contract, cfg.exec_steps) for cond in cfg.conditions},
        }
        if cfg.per_condition_selection:
            entry["selection_by_condition"] = {
                cond: rank_monitors(body_episodes(per_cond_eps[cond]), config, cfg.resamples, cfg.seed, SELECTION_ALPHA)
                for cond in cfg.conditions if cond != "none"}
        policies[spec] = entry
    shifts = shift_results(out, cfg, folders, config, policies)
    if cfg.detection:
        from safecontract.lab.experiment.detection import detection_results

        expert_success = {w: (row.get("expert") or {}).get("success_rate") for w, row in shifts.items()}
        for spec in cfg.policies:
            policies[spec]["detection"] = detection_results(out, cfg, spec, folders[spec], contract, config,
                                                            expert_success)
    # Rounded (6 d.p.) and with non-finite values as None: strict JSON, stable across platforms.
    return round_tree({
        "experiment": {**cfg.identity(), "seeds": [cfg.seed, cfg.seed + cfg.episodes - 1],
                       "calibration_seeds": ([cfg.calibration_seed, cfg.calibration_seed + cfg.n_calibration - 1]
                                             if cfg.detection else None),
                       "demo_seed": cfg.seed + DEMO_SEED_OFFSET, "n_demos": len(demos),
                       "contract": {"name": contract.get("name"), "lower": contract.get("lower"),
                                    "upper": contract.get("upper"), "max_delta": contract.get("max_delta"),
                                    "state_key": contract.get("state_key"), "alarm": contract.get("alarm"),
                                    "schema_version": contract.get("schema_version")},
                       "monitor_config": config.to_dict(),
                       "condition_modes": {c: CONDITIONS[c] for c in cfg.conditions}},
        "metrics": {"paper": list(PAPER_METRICS), "corrected": list(CORRECTED_METRICS),
                    # other registered families (sample dispersion's only with --samples: else it has no data)
                    "other": [m for m in metric_names() if m not in ALL_METRICS
                              and (cfg.samples > 1 or m not in SampleDispersion.metrics)],
                    "baseline": list(BASELINE_METRICS)},
        "policies": policies,
        "shifts": shifts,
    })


def shift_results(out: Path, cfg: ExperimentConfig, folders: dict[str, str], config: Any,
                  policies: dict[str, Any]) -> dict[str, Any]:
    """Per shifted world: each policy's success there against its own in distribution (condition
    ``none``), and the expert's (the world's difficulty). Adds ``policies[spec]["shifts"][world]`` (the
    run's condition summary and trust numbers) and returns the table keyed by the shift's text.

    A world is *benign* for a policy when its success rate there is not below its in-distribution rate
    (point estimates; ``fisher_p_vs_in_distribution`` says how sure that is).
    """
    from scipy.stats import fisher_exact  # the guard core's fisher_exact_p is this; its module is not public API

    from safecontract.clients.runfolder import read_index

    def fisher_p(k_a: int, n_a: int, k_b: int, n_b: int) -> float:
        return float(fisher_exact([[k_a, n_a - k_a], [k_b, n_b - k_b]], alternative="two-sided").pvalue)

    expert = EXPERTS.get(cfg.task)
    table: dict[str, Any] = {}
    for world in cfg.shift_worlds():
        name = str(world)
        row: dict[str, Any] = {"folder": world.slug, "condition": SHIFT_CONDITION, "expert": None, "policies": {}}
        for spec in cfg.policies:
            rel = f"{folders[spec]}/{world.slug}"
            eps = finished(out / rel, cfg.episodes)
            index = read_index(out / rel)
            errors = sum(1 for i in range(cfg.episodes) if (index.get(i) or {}).get("error"))
            summ = condition_summary(eps, config, errors)
            summ["trust"] = trust_summary(eps)
            summ["missing"] = sum(1 for i in range(cfg.episodes) if i not in index)
            summ["folder"] = rel
            ref = policies[spec]["conditions"][SHIFT_CONDITION]
            both = bool(summ["episodes"] and ref["episodes"])
            summ["success_rate_in_distribution"] = ref["success_rate"]
            p = fisher_p(summ["successes"], summ["episodes"], ref["successes"], ref["episodes"]) if both else None
            summ["fisher_p_vs_in_distribution"] = _r(p)
            summ["benign"] = bool(summ["success_rate"] >= ref["success_rate"]) if both else None
            policies[spec].setdefault("shifts", {})[name] = summ
            brief = {k: summ[k] for k in ("episodes", "successes", "success_rate", "wilson_ci95",
                                          "success_rate_in_distribution", "fisher_p_vs_in_distribution", "benign")}
            row["policies"][spec] = {"label": policies[spec]["label"], **brief}
            if spec == expert:
                row["expert"] = {"spec": spec, **brief}
        expert_rate = (row["expert"] or {}).get("success_rate")
        for spec in cfg.policies:
            row["policies"][spec]["expert_success_rate"] = expert_rate
            policies[spec]["shifts"][name]["expert_success_rate"] = expert_rate
        table[name] = row
    return table


__all__ = ["analyze_experiment", "condition_summary", "finished", "monitor_config_for", "rank_monitors", "round_tree",
           "shift_results"]
