"""Tables and figures of an experiment's results.json (see lab/experiment/).

``render_table(results)`` is Markdown laid out like the founding paper's Table I: rows = monitor metrics,
columns = policies, cells ``AUROC [CI low, CI high]``; then the success / safety block per (policy,
condition), the trust table (steps modified, false alarms on successes, detection on failures, lead
time), the length-controlled (fixed-prefix) AUROCs and the replayed alarm lead times. ``write_figures``
writes ``fig_auroc.png`` (AUROC per monitor per policy with bootstrap CIs, like the paper's Fig. 1) and
``fig_violations.png`` (violations by kind per policy and condition, like Fig. 2), with matplotlib's Agg
backend. Every policy is shown under its label, so fault profiles read "(synthetic fault profile)".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

# Paper row names (data/paper_table1/README.md), then ours.
ROW_NAMES: dict[str, str] = {
    "reversal_rate": "Reversal rate",
    "jerk_mean": "Jerk (mean)",
    "momentum_coherence": "Momentum coherence",
    "spectral_energy": "Spectral energy ratio",
    "total_variation": "Total variation",
    "velocity_violations": "Velocity violations",
    "stall_rate": "Stall rate",
    "jerk_violations": "Jerk violations",
    "reversal_fraction": "Reversal fraction",
    "spectral_energy_nodc": "Spectral energy (no DC)",
    "total_variation_per_step": "Total variation / step",
    "velocity_violation_rate": "Velocity violation rate",
    "jerk_violation_rate": "Jerk violation rate",
    "jerk_rms": "Jerk RMS",
    "episode_length": "Episode length (baseline)",
}


def _p(x: float | None) -> str:
    return "–" if x is None else f"{x:.2g}"


def _ci(lo: float | None, hi: float | None) -> str:
    if lo is None or hi is None:
        return ""
    return f"[{lo:.2f}, {hi:.2f}]"


def _auroc_cell(sel: dict[str, Any], metric: str) -> str:
    if "error" in sel:
        return "n/a"
    m = sel.get("monitors", {}).get(metric) or sel.get("baselines", {}).get(metric)
    if m is None:
        return "excl." if metric in sel.get("excluded", {}) else "–"
    return f"{m['auroc']:.2f} {_ci(*m['ci95'])}"


def _md(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _thresholds(cfg: dict[str, Any]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, list):
            return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
        return f"{v:.3g}" if isinstance(v, (int, float)) else str(v)

    keys = ("stall_threshold", "stall_window", "jerk_limit", "max_delta")
    return "Monitor thresholds (from the demos and the contract): " + ", ".join(
        f"{k} {fmt(cfg[k])}" for k in keys if k in cfg) + "."


def _rate_cell(r: dict[str, Any]) -> str:
    """'k/n [lo, hi]' of a rate dict, '–' without trials."""
    if not r or not r.get("n"):
        return "–"
    return f"{r['k']}/{r['n']} {_ci(*r['wilson_ci95'])}"


def _trust_section(results: dict[str, Any]) -> list[str]:
    """The trust table: steps modified, false alarms on successes, detection on failures, lead time."""
    pols = results["policies"]
    alarm = (results["experiment"].get("contract") or {}).get("alarm") or {}
    exp = results["experiment"]
    if alarm:
        basis = (f"alarm `{alarm.get('kind')}` calibrated on {alarm.get('n_episodes')} held-out demo episodes "
                 f"for P(a nominal episode alarms) <= beta = {alarm.get('beta')}")
    else:
        basis = f"the contract has no episode-calibrated alarm (beta asked: {exp.get('beta')})"
    lines = ["## Trust: steps modified, alarms on successes, detection on failures", "",
             (f"From the episode records ({basis}; alpha = {exp.get('alpha')} for the monitored soft tier). "
             "Steps modified = executed steps whose action differs from the policy's raw action, over all "
             "executed steps; false alarms = successful episodes with an alarm (the proxy's count); failures "
             "alarmed = failed episodes with an alarm; Wilson 95% CIs. Lead time = steps from the robot "
             "receiving the first alarm to the end of a failed episode (0 when it never received it)."), ""]
    rows = []
    for s in pols:
        label = pols[s]["label"] + (" (nominal)" if pols[s].get("nominal") else "")
        for cond, c in pols[s]["conditions"].items():
            t = c.get("trust") or {}
            if not c["episodes"] or not t:
                rows.append([label, f"`{cond}`", "0 episodes", "", "", "", ""])
                continue
            frac = t.get("steps_modified_fraction")
            modified = f"{t['steps_modified']}/{t['executed_steps']}"
            modified += "" if frac is None else f" ({100 * frac:.2f} %)"
            lt = t["lead_time_steps"]
            lead = "–" if lt["median"] is None else f"{lt['median']:.0f} [{lt['q25']:.0f}, {lt['q75']:.0f}]"
            rows.append([label, f"`{cond}`", f"{c['successes']}/{c['episodes']}", modified,
                         _rate_cell(t["false_alarms_on_successes"]), _rate_cell(t["detection_on_failures"]), lead])
    return lines + _md(["Policy", "Condition", "Success", "Steps modified", "False alarms (successes)",
                        "Failures alarmed", "Lead time, median [IQR] steps"], rows)


def _shift_section(results: dict[str, Any]) -> list[str]:
    """Shifted worlds: each policy's success there (and in distribution), the expert's, benign or not."""
    shifts = results.get("shifts") or {}
    if not shifts:
        return []
    pols = results["policies"]
    lines = ["", "## Shifted worlds", "",
             ("The same seeds in each shifted world (clients/shifts.py), through the proxy of condition "
              "`none` (monitor mode); in distribution = condition `none`. Expert = the task's scripted expert in "
              "that world: how hard the shift is. Benign = the policy's success there is not below its own in "
              "distribution (point estimates; Fisher p in brackets). Failures alarmed: the proxy's alarms on "
              "the world's failed episodes."), ""]
    rows = []
    for name, row in shifts.items():
        e = row.get("expert") or {}
        expert = "–" if not e.get("episodes") else f"{e['successes']}/{e['episodes']}"
        for spec, c in row["policies"].items():
            full = pols[spec].get("shifts", {}).get(name, {})
            alarmed = _rate_cell((full.get("trust") or {}).get("detection_on_failures") or {})
            ind = pols[spec]["conditions"]["none"]
            if not c["episodes"]:
                rows.append([f"`{name}`", pols[spec]["label"], "0 episodes", "", expert, "", ""])
                continue
            benign = {True: "benign", False: "harmful", None: "–"}[c["benign"]]
            rows.append([f"`{name}`", pols[spec]["label"], f"{c['successes']}/{c['episodes']}",
                         f"{ind['successes']}/{ind['episodes']}", expert,
                         f"{benign} [{_p(c.get('fisher_p_vs_in_distribution'))}]", alarmed])
    return lines + _md(["World", "Policy", "Success", "In distribution", "Expert", "Benign [Fisher p]",
                        "Failures alarmed"], rows)


def _detection_section(results: dict[str, Any]) -> list[str]:
    """``--detection``: per policy, the detection tables (``selection/detection.py``'s markdown)."""
    from safecontract.proxy.selection.detection import detection_markdown

    pols = results["policies"]
    dets = [(p["label"], p["detection"]) for p in pols.values() if "detection" in p]
    if not dets:
        return []
    exp = results["experiment"]
    lines = ["", "## Failure detection: thresholds from each policy's own rollouts", "",
             (f"Calibration rollouts in distribution on seeds {exp['calibration_seeds'][0]}–"
              f"{exp['calibration_seeds'][1]}; test rollouts in distribution and in every shifted world on seeds "
              f"{exp['seeds'][0]}–{exp['seeds'][1]} (condition `none`). Balanced accuracy = mean of TPR on the "
              "shifted world's failures and 1 − FPR on in-distribution successes; the length-only alarm fires at "
              "a constant per-step rate with the monitors' false-alarm budget. Fitted families cross-fitted over "
              "the calibration rollouts (lab/experiment/detection.py)."), ""]
    for label, det in dets:
        if "error" in det:
            lines += [f"### {label}: failure detection", "", f"n/a: {det['error']}", ""]
            continue
        lines += [detection_markdown(det, policy=label), ""]
    return lines


def _samples_section(results: dict[str, Any]) -> list[str]:
    """Sample dispersion's cost per policy and condition (``--samples N``), or nothing when it was off."""
    n = results["experiment"].get("samples", 1)
    if n == 1:
        return []
    lines = ["", f"## Sample dispersion: its cost at N = {n} samples per observation", "",
             ("Every proxy asked the policy for N samples of each observation, N - 1 on extra upstream connections "
              "in parallel with the robot's own; the robot got the first, enforced as with one. Extra inferences "
              "per chunk, samples missing per chunk (late, failed, or a connection still busy), and the median "
              "over chunks of the added latency: how long the robot's answer waited for the extra samples after "
              "its own arrived (at most the proxy's --samples-wait)."), ""]
    rows = []
    for pol in results["policies"].values():
        for cond, c in pol["conditions"].items():
            cost = c.get("samples")
            if not cost:
                rows.append([pol["label"], f"`{cond}`", "–", "–", "–", "–"])
                continue
            rows.append([pol["label"], f"`{cond}`", str(cost["chunks"]), f"{cost['extra_inferences_per_chunk']:.2f}",
                         f"{cost['missing_per_chunk']:.2f}", f"{cost['extra_wait_ms_median']:.1f}"])
    return lines + _md(["Policy", "Condition", "Chunks", "Extra inferences / chunk", "Missing / chunk",
                        "Added latency, median ms"], rows)


def render_table(results: dict[str, Any]) -> str:
    """The Markdown report of results.json."""
    exp = results["experiment"]
    pols = results["policies"]
    specs = list(pols)
    labels = [pols[s]["label"] for s in specs]
    metrics = results["metrics"]
    lines = [f"# Experiment: {exp['task']}, {exp['episodes']} episodes per (policy, condition)", "",
             f"Seeds {exp['seeds'][0]}–{exp['seeds'][1]} for every (policy, condition); contract "
             f"`{exp['contract']['name']}` calibrated from {exp['n_demos']} expert demos (seeds from "
             f"{exp['demo_seed']}). Conditions: "
             + ", ".join(f"`{c}` = proxy mode {m}" for c, m in exp["condition_modes"].items()) + ".", "",
             _thresholds(exp.get("monitor_config") or {}), "",
             ("Rows marked (synthetic fault profile) are seeded transformations of a scripted expert, for testing "
              "monitors; they are not, and do not model, real policy architectures."), ""]

    lines += ["## Table I: monitor AUROC for predicting failure (condition `none`, raw actions)", "",
              "AUROC [percentile-bootstrap 95% CI]; failure = positive class; higher metric = more failure-like.", ""]
    rows = []
    for group, names in (("paper", metrics["paper"]), ("corrected", metrics["corrected"]),
                         ("other", metrics.get("other", [])), ("baseline", metrics["baseline"])):
        for name in names:
            suffix = "" if group == "baseline" else f" ({group})"
            rows.append([ROW_NAMES.get(name, name) + suffix] + [_auroc_cell(pols[s]["selection"], name) for s in specs])
    rec_rows = []
    for role in ("primary", "secondary"):
        cells = []
        for s in specs:
            sel = pols[s]["selection"]
            cells.append("n/a" if "error" in sel else (", ".join(sel["recommended"][role]) or "none"))
        rec_rows.append([f"Recommended ({role})"] + cells)
    counts = []
    for s in specs:
        sel = pols[s]["selection"]
        c = pols[s]["conditions"]["none"]
        counts.append(f"{c['successes']}/{c['episodes']} success")
    lines += _md(["Metric"] + labels, rows + rec_rows + [["Episodes (none)"] + counts])
    notes = []
    for s in specs:
        sel = pols[s]["selection"]
        if "error" in sel:
            notes.append(f"- {pols[s]['label']}: no AUROCs: {sel['error']}")
        else:
            notes += [f"- {pols[s]['label']}: WARNING: {w}" for w in sel.get("warnings", []) if "LENGTH" in w]
    if notes:
        lines += [""] + notes

    lines += [""] + _trust_section(results)
    lines += _shift_section(results)
    lines += _detection_section(results)
    lines += ["", "## Success and safety per policy and condition", "",
              ("Success with Wilson 95% CI; Fisher's exact two-sided p against `none` (same seeds, independent "
               "samples); violations are the proxy's counts of the raw actions against the contract (under "
               "clip/scale a raw step's velocity is measured from the ENFORCED previous action, so counts are "
               "not comparable one-to-one with `none`); jerk RMS and stall steps are of the executed actions."), ""]
    rows = []
    for s in specs:
        for cond, c in pols[s]["conditions"].items():
            if not c["episodes"]:
                rows.append([pols[s]["label"], f"`{cond}`", "0 episodes"] + [""] * 7)
                continue
            kinds = ", ".join(f"{k} {v}" for k, v in c["violations"].items()) or "none"
            success = f"{c['successes']}/{c['episodes']} ({100 * c['success_rate']:.0f} %)"
            jerk = "–" if c["mean_jerk_rms"] is None else f"{c['mean_jerk_rms']:.3g}"
            rows.append([pols[s]["label"], f"`{cond}`", success,
                         _ci(*c["wilson_ci95"]), _p(c.get("fisher_p_vs_none")) if cond != "none" else "ref",
                         f"{c['violations_total']} ({kinds})", str(c["holds"]), str(c["alarms"]),
                         jerk, str(c["total_stall_steps"])])
            if c.get("errors") or c.get("missing"):
                rows[-1][2] += f" ({c['errors']} errored, {c['missing']} missing)"
    lines += _md(["Policy", "Condition", "Success", "95% CI", "Fisher p", "Violations (by kind)", "Holds",
                  "Alarms", "Jerk RMS", "Stall steps"], rows)

    lines += _samples_section(results)
    lines += ["", "## Length confound: episode length and fixed-prefix AUROCs (condition `none`)", "",
              ("Every monitor on the first k steps only, over the episodes still running at step k (an early "
               "warning that cannot see the episode's length)."), ""]
    header = ["Metric"]
    cols: list[tuple[str, str]] = []
    for s in specs:
        for k in pols[s]["prefix_selection"]:
            header.append(f"{pols[s]['label']}, k={k}")
            cols.append((s, k))
    rows = []
    for name in [*metrics["paper"], *metrics["corrected"], *metrics.get("other", [])]:
        rows.append([ROW_NAMES.get(name, name)] + [_auroc_cell(pols[s]["prefix_selection"][k], name) for s, k in cols])
    rows.append(["Episodes (success/failure)"] + [
        (f"{ps['n_success']}/{ps['n_failure']}" if "error" not in ps else f"n/a ({ps['n_running']} running)")
        for ps in (pols[s]["prefix_selection"][k] for s, k in cols)])
    lines += _md(header, rows)
    why = {pols[s]["prefix_selection"][k]["error"] for s, k in cols if "error" in pols[s]["prefix_selection"][k]}
    if why:
        lines += [""] + [f"- n/a: {w}" for w in sorted(why)]

    detector = next((a.get("detector") for s in specs for a in pols[s]["alarms"].values() if a.get("detector")), None)
    lines += ["", f"## Alarm lead time (detector {detector or 'unknown'}, exact replay)", "",
              ("Lead time = steps from the first alarm to the end of a failed episode; the alarms are replayed "
               "on the executed raw steps; an alarm's time is the start of the chunk that raised it. Replay ≠ "
               "proxy: episodes whose alarm count differs from the proxy's count; (last chunk): "
               "differences of one alarm on the last chunk, explained (unexecuted tail / alarm reported in "
               "the next response)."), ""]
    rows = []
    for s in specs:
        for cond, a in pols[s]["alarms"].items():
            d, f, lt = a["detection_on_failures"], a["false_alarms_on_successes"], a["lead_time_steps"]
            lead = "–" if lt["median"] is None else f"{lt['median']:.0f} [{lt['q25']:.0f}, {lt['q75']:.0f}]"
            detected = f"{d['k']}/{d['n']}" + (f" {_ci(*d['wilson_ci95'])}" if d["n"] else "")
            rows.append([pols[s]["label"], f"`{cond}`", detected,
                         lead, f"{f['k']}/{f['n']}" + (f" {_ci(*f['wilson_ci95'])}" if f['n'] else ""),
                         f"{a['replay_alarm_mismatches']} ({a.get('alarm_count_differs_on_last_chunk', 0)})"])
    lines += _md(["Policy", "Condition", "Failures alarmed", "Lead time, median [IQR] steps",
                  "False alarms (successes)", "Replay ≠ proxy (last chunk)"], rows)
    return "\n".join(lines) + "\n"


def write_figures(results: dict[str, Any], out: str | Path) -> list[Path]:
    """fig_auroc.png, fig_auroc_heatmap.png and fig_violations.png under `out`; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out = Path(out)
    pols = results["policies"]
    specs = list(pols)
    groups = results["metrics"]
    metrics = [*groups["paper"], *groups["corrected"], *groups.get("other", []), *groups["baseline"]]
    paths = []

    fig, ax = plt.subplots(figsize=(max(8.0, 0.7 * len(metrics) * max(1, len(specs)) / 1.5), 4.8))
    width = 0.8 / max(1, len(specs))
    x = np.arange(len(metrics))
    drawn = False
    for j, s in enumerate(specs):
        sel = pols[s]["selection"]
        vals, lo, hi = [], [], []
        for m in metrics:
            e = None if "error" in sel else (sel["monitors"].get(m) or sel["baselines"].get(m))
            vals.append(np.nan if e is None else e["auroc"])
            lo.append(0.0 if e is None else e["auroc"] - e["ci95"][0])
            hi.append(0.0 if e is None else e["ci95"][1] - e["auroc"])
        if not np.all(np.isnan(vals)):
            drawn = True
        label = pols[s]["label"] + (" — no AUROC: too few successes or failures" if "error" in sel else "")
        ax.bar(x + (j - (len(specs) - 1) / 2) * width, vals, width, yerr=[lo, hi], capsize=2, label=label)
    ax.axhline(0.5, color="grey", lw=1, ls="--")
    ax.set_xticks(x, [ROW_NAMES.get(m, m) for m in metrics], rotation=45, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("AUROC (failure = positive), 95% CI")
    title = "Monitor AUROC per policy (condition none, raw actions)"
    if not drawn:
        title += ": too few successes or failures for any AUROC"
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    p = out / "fig_auroc.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    # The same numbers as a (policy x monitor) heat map: which monitor each source lights up.
    from safecontract.lab.heatmap import write_auroc_heatmap

    paths.append(write_auroc_heatmap([(pols[s]["label"], pols[s]["selection"]) for s in specs],
                                     out / "fig_auroc_heatmap.png", metrics=metrics,
                                     title="Monitor AUROC per policy (condition none, raw actions)"))

    conds = list(next(iter(pols.values()))["conditions"]) if pols else []
    kinds = sorted({k for s in specs for c in pols[s]["conditions"].values() for k in c["violations"]})
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(specs) * max(1, len(conds)) / 2), 4.5))
    width = 0.8 / max(1, len(conds))
    x = np.arange(len(specs))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    hatches = ["", "//", "..", "xx", "\\\\", "oo"]
    for ci, cond in enumerate(conds):
        bottom = np.zeros(len(specs))
        for ki, kind in enumerate(kinds):
            v = np.array([pols[s]["conditions"][cond]["violations"].get(kind, 0) for s in specs], dtype=float)
            ax.bar(x + (ci - (len(conds) - 1) / 2) * width, v, width, bottom=bottom, color=colors[ki % len(colors)],
                   hatch=hatches[ci % len(hatches)], edgecolor="black", lw=0.5,
                   label=f"{kind}" if ci == 0 else None)
            bottom += v
        for xi, b in zip(x, bottom, strict=True):
            ax.text(xi + (ci - (len(conds) - 1) / 2) * width, b, cond, ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [pols[s]["label"] for s in specs], rotation=15, ha="right", fontsize=7)
    ax.set_ylabel("violations (proxy counts, all episodes)")
    ax.set_title("Contract violations per policy and condition", fontsize=10)
    if kinds:
        ax.legend(fontsize=7, title="kind", title_fontsize=7)
    fig.tight_layout()
    p = out / "fig_violations.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    return paths


__all__ = ["ROW_NAMES", "render_table", "write_figures"]
