"""What `safecontract demo` prints at the end: the finding, one reading per signature, the length check, trust.

``format_demo_summary(results)`` renders ``summary.json``'s body (``lab/demo.py`` builds it):

1. per source: outcomes, violations, holds, alarms;
2. per source: the monitor ranking (``POST /v1/monitors/select``) and its *signature*: the best monitor
   with its AUROC and CI and a one-line reading of what it measures;
3. the length-confound check: failed PushT episodes are time-outs, so episode length alone predicts
   failure and count-type monitors (sums over the episode) rank by length. When episode length does
   about as well as the best monitor (``select``'s own warning), the signature is the best
   *length-normalised* monitor, and the ranking on the first ``prefix`` steps of every episode (which
   cannot see the length) is shown beside it;
4. the finding: whether the sources' signatures differ (the paper's claim);
5. the trust numbers: executed steps the proxy modified, alarms on successful episodes and
   on failed ones, with Wilson CIs, and the contract's alarm guarantee; the first row is the nominal
   reference, the task's expert alone (``results["nominal"]``), when the demo ran it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

#: Sum/count monitors that grow with the episode's length (proxy/monitors/action_stream.py: "a sum", "a count").
LENGTH_DRIVEN: frozenset[str] = frozenset({"total_variation", "velocity_violations", "jerk_violations"})

#: What a high value of each monitor means in a failed episode (one line per signature).
READINGS: dict[str, str] = {
    "stall_rate": "stuck: failed episodes spend more steps not moving",
    "reversal_rate": "jittery: failed episodes reverse direction more often",
    "reversal_fraction": "jittery: failed episodes reverse direction more often",
    "jerk_mean": "jerky: failed episodes have larger third differences (fast, uneven motion)",
    "jerk_rms": "jerky: failed episodes have larger third differences (fast, uneven motion)",
    "jerk_violations": "jerky: more steps exceed the demonstrations' jerk limit",
    "jerk_violation_rate": "jerky: more steps exceed the demonstrations' jerk limit",
    "spectral_energy": "high-frequency: more of the motion's energy is in fast oscillation",
    "spectral_energy_nodc": "high-frequency: more of the motion's energy is in fast oscillation",
    "momentum_coherence": "erratic: steps turn against the recent direction of motion",
    "total_variation": "restless: more motion in total (a sum, so longer episodes score higher too)",
    "total_variation_per_step": "restless: larger steps on average",
    "velocity_violations": "jumpy: more steps faster than the demonstrations ever moved",
    "velocity_violation_rate": "jumpy: more steps faster than the demonstrations ever moved",
}


def _ci(m: Mapping[str, Any]) -> str:
    lo, hi = m.get("ci95") or (float("nan"), float("nan"))
    return f"[{lo:.2f}, {hi:.2f}]"


def length_confounded(selection: Mapping[str, Any]) -> bool:
    """True when select's LENGTH CONFOUND warning fired for this ranking."""
    return any("LENGTH CONFOUND" in w for w in selection.get("warnings", []))


def signature(selection: Mapping[str, Any]) -> tuple[str, dict[str, Any], bool] | None:
    """(monitor, its entry, length_normalised_pick) of a ranking, or None when the statistics support none.

    Only a monitor the ranking recommends (``primary`` or ``secondary``: its AUROC is told apart from chance
    after Holm's correction) can be a signature: the best of them, except under the length confound, where it
    is the best recommended monitor that is not a sum or count over the episode (LENGTH_DRIVEN), so that the
    signature is not episode length in disguise. None when no monitor is recommended (every one "avoid"), or
    under the confound when only length-driven ones are.
    """
    ranking = list(selection.get("ranking") or [])
    rec = selection.get("recommended") or {}
    supported = set(rec.get("primary") or ()) | set(rec.get("secondary") or ())
    candidates = [m for m in ranking if m in supported]
    if not candidates:
        return None
    pick = candidates[0]
    if length_confounded(selection):
        rest = [m for m in candidates if m not in LENGTH_DRIVEN]
        if not rest:
            return None
        pick = rest[0]
    return pick, selection["monitors"][pick], pick != ranking[0]


def no_signature_reason(selection: Mapping[str, Any]) -> str:
    """Why ``signature`` found none (for the printed summary)."""
    if not selection.get("ranking"):
        return "no monitor could be evaluated"
    if length_confounded(selection):
        return ("no signature: the only monitors told apart from chance are sums or counts over the episode, "
                "and episode length alone does as well (length confound)")
    return "no signature: no monitor is told apart from chance (the ranking marks every one 'avoid')"


def short_error(err: str | None) -> str:
    """The human part of a REST error ("HTTP 422: {"detail": "..."}" -> the detail)."""
    if not err:
        return "unknown error"
    if "{" in err:
        try:
            return str(json.loads(err[err.index("{"):]).get("detail", err))
        except (ValueError, AttributeError):
            pass
    return err


def _rows(results: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """(label, entry) of the nominal reference (when it ran) and of every source."""
    rows: list[tuple[str, Mapping[str, Any]]] = []
    if results.get("nominal"):
        rows.append((f"{results['nominal']['spec']} (nominal)", results["nominal"]))
    return rows + list(results["profiles"].items())


def _outcome_table(results: Mapping[str, Any]) -> list[str]:
    from safecontract.proxy.selection.stats import wilson_ci

    header = (f"{'source':<40} {'success':>9} {'95% CI':>13} {'steps':>6}  {'violations by kind':<36} "
              f"{'holds':>5} {'alarms':>6}")
    lines = [header, "-" * len(header)]
    for spec, entry in _rows(results):
        s = entry["summary"]
        n, k = int(s.get("episodes", 0)), int(s.get("successes", 0))
        lo, hi = wilson_ci(k, n) if n else (float("nan"), float("nan"))
        kinds = s.get("violations") or {}
        viol = ", ".join(f"{kk} {vv:,}" for kk, vv in sorted(kinds.items())) or "none"
        lines.append(f"{spec:<40} {k:>3}/{n:<5} [{lo:.2f}, {hi:.2f}] {(s.get('mean_steps') or float('nan')):>6.0f}  "
                     f"{viol:<36} {int(s.get('holds', 0)):>5} {int(s.get('alarms', 0)):>6}")
    return lines


def _signature_lines(spec: str, entry: Mapping[str, Any], prefix: int) -> list[str]:
    sel = entry.get("selection")
    if sel is None:
        return [f"  {spec}: not ranked: {short_error(entry.get('selection_error'))}"]
    sig = signature(sel)
    if sig is None:
        return [f"  {spec}: {no_signature_reason(sel)}"]
    name, m, normalised = sig
    lines = [f"  signature: {name}  AUROC {m['auroc']:.2f} {_ci(m)}  ->  {READINGS.get(name, name)}"]
    length = (sel.get("baselines") or {}).get("episode_length")
    if length is not None:
        best = sel["ranking"][0]
        verdict = "CONFOUNDED" if length_confounded(sel) else "ok"
        lines.append(f"  length check: {verdict}: episode length alone AUROC {length['auroc']:.2f} {_ci(length)}, "
                     f"best monitor {best} {sel['monitors'][best]['auroc']:.2f}"
                     + (f"; the signature is the best length-normalised monitor instead of {best}" if normalised
                        else ""))
    pre = entry.get("prefix_selection")
    if pre is not None and pre.get("ranking"):
        pb = pre["ranking"][0]
        pm = pre["monitors"][pb]
        own = pre["monitors"].get(name)
        lines.append(f"  first {prefix} steps only (length-free; {pre['n_success']} ok / {pre['n_failure']} failed "
                     f"still running): best {pb} {pm['auroc']:.2f} {_ci(pm)}"
                     + (f"; {name} {own['auroc']:.2f} {_ci(own)}" if own is not None and pb != name else ""))
    elif entry.get("prefix_error"):
        lines.append(f"  first {prefix} steps only: not ranked: {short_error(entry['prefix_error'])}")
    return lines


def finding_lines(results: Mapping[str, Any]) -> list[str]:
    """The headline: each ranked source's signature, and whether they differ."""
    sigs: dict[str, tuple[str, dict[str, Any]]] = {}
    unsupported: dict[str, str] = {}
    for spec, entry in results["profiles"].items():
        sel = entry.get("selection")
        sig = signature(sel) if sel else None
        if sig is not None:
            sigs[spec] = (sig[0], sig[1])
        elif sel:
            unsupported[spec] = no_signature_reason(sel)
    lines = ["", "== the finding: which monitor each failure source lights up =="]
    for spec, why in unsupported.items():
        lines.append(f"  {spec:<40} {why}")
    if not sigs:
        if unsupported:
            return lines + ["=> no source has a signature the statistics support"]
        return lines + ["no source had enough successes and failures to rank (need 5 of each)"]
    for spec, (name, m) in sigs.items():
        lines.append(f"  {spec:<40} {name:<26} AUROC {m['auroc']:.2f} {_ci(m)}")
    distinct = {name for name, _ in sigs.values()}
    if len(sigs) < 2:
        lines.append("=> only one source has a supported signature: no comparison")
    elif len(distinct) == len(sigs):
        lines.append("=> different failure sources light up different monitors (each source's own signature)")
    elif len(distinct) == 1:
        lines.append(f"=> every source lights up the same monitor ({next(iter(distinct))}): no difference shown")
    else:
        lines.append("=> some sources share their best monitor")
    return lines


def rate_text(r: Mapping[str, Any] | None) -> str:
    """'k/n [lo, hi]' of a rate dict (``alarms.rate``: Wilson 95 %), '-' without trials."""
    if not r or not r.get("n"):
        return "-"
    lo, hi = r.get("wilson_ci95") or (float("nan"), float("nan"))
    return f"{r['k']}/{r['n']} [{lo:.2f}, {hi:.2f}]"


def trust_lines(results: Mapping[str, Any]) -> list[str]:
    """The trust numbers per source: steps modified, alarms on successes, detection on failures."""
    alarm = results.get("alarm") or {}
    lines = ["", "== trust: what the proxy changed, and what its alarm said =="]
    if alarm:
        lines.append(f"alarm {alarm.get('kind')}: threshold from {alarm.get('n_episodes')} held-out demonstration "
                     f"episodes, P(a nominal episode alarms) <= beta = {alarm.get('beta')}")
    header = (f"{'source':<40} {'steps modified':>20} {'alarms on successes':>22} {'alarms on failures':>22} "
              f"{'lead (median)':>13}")
    lines += [header, "-" * len(header)]
    for spec, entry in _rows(results):
        t = entry.get("trust") or {}
        if not t:
            continue
        frac = t.get("steps_modified_fraction")
        mod = f"{t['steps_modified']:,}/{t['executed_steps']:,}" + ("" if frac is None else f" ({100 * frac:.2f}%)")
        lead = (t.get("lead_time_steps") or {}).get("median")
        lead_text = "-" if lead is None else f"{lead:.0f} steps"
        lines.append(f"{spec:<40} {mod:>20} {rate_text(t.get('false_alarms_on_successes')):>22} "
                     f"{rate_text(t.get('detection_on_failures')):>22} {lead_text:>13}")
    if results.get("nominal"):
        lines.append("(nominal: the expert alone, what a healthy policy gets from the proxy; alarms on successes of a "
                     "fault profile are not all false: a degraded episode may still succeed)")
    else:
        lines.append("(alarms on successes of a fault profile are not all false: a degraded episode may still succeed)")
    return lines


def format_demo_summary(results: Mapping[str, Any], format_ranking_table: Any) -> str:
    """The whole end-of-demo text (module docstring)."""
    prefix = int(results.get("prefix_steps", 50))
    kind = (results.get("sources") or {}).get("kind", "synthetic")
    what = "synthetic fault profiles of the scripted expert" if kind == "synthetic" else f"{kind} sources"
    lines = ["", f"== summary ({what}) =="]
    lines += _outcome_table(results)
    for spec, entry in results["profiles"].items():
        desc = entry.get("description") or ""
        lines.append(f"\n-- {spec}{f' ({desc})' if desc else ''}: monitor ranking "
                     "(AUROC for predicting failure, 95% bootstrap CI) --")
        if "selection" in entry:
            lines.append(format_ranking_table(entry["selection"]))
        else:
            lines.append(f"not available: {short_error(entry.get('selection_error'))}")
        lines += _signature_lines(spec, entry, prefix)
    lines += finding_lines(results)
    lines += trust_lines(results)
    return "\n".join(lines)


__all__ = ["LENGTH_DRIVEN", "READINGS", "finding_lines", "format_demo_summary", "length_confounded",
           "no_signature_reason", "short_error",
           "signature", "trust_lines"]
