"""Failure detection scored as the literature scores it: calibrated alarms, in distribution and under shifts.

Protocol (``docs/design/failure_prediction.md`` and the literature it reads): a policy's rollouts come in three sets of
:class:`~safecontract.proxy.alarm.policy_calibration.EpisodeTrace`, on seeds of their own:

``calibration``      in-distribution rollouts whose successes (or all of them, when successes are too few and
                     ``fallback="all"``) set each monitor's threshold (``calibrate_policy``: the conformal
                     quantile of per-episode maxima, P(a new success alarms) <= β);
``test``             in-distribution test rollouts;
``shifts``           per shifted world (its canonical string, e.g. ``block_scale=1.4``) its test rollouts, on the
                     same seeds as ``test`` (never calibration seeds).

Scored entries: every monitor alone, and pairs of monitors: ``a+b`` (both: alarm when both have crossed, at the
later crossing) and ``a|b`` (either: at the earlier crossing), each component at its own calibrated threshold.
(``a+b`` keeps P(false alarm) <= β; ``a|b`` only <= 2β, by the union bound.)

Per entry and world:
- TPR = alarmed failures / failures, FPR = alarmed successes / successes, with Wilson 95 % intervals;
- balanced accuracy of a shift = mean(TPR on the shifted world's failures, 1 − FPR on the in-distribution
  TEST successes): quiet when all is nominal, loud when a shift breaks the policy. In-distribution failures are
  reported beside it (``in_distribution``), never folded in;
- median lead = median over alarmed failures of (episode length − alarm step);
- AUROC at steps s (50 / 100 / 150 / 200) among episodes still running (length > s), each scored by its running
  maximum over the values known by step s. In distribution: failures against successes; under a shift: the
  shifted world's failures against the in-distribution test successes (the two sides of the balanced
  accuracy). None where a side is empty. A pair is scored by the min (``+``) or max (``|``) of its components'
  running maxima mapped through the calibration maxima's empirical CDF (mid-ranks): the ordering its alarm uses;
- the length-only alarm, the check that a score is not "failures last longer": it fires at a constant per-step
  hazard h, P(it fires in an episode of T steps) = 1 − (1 − h)^T, with h set by bisection so that its mean over
  the calibration episodes the thresholds rest on equals (n − k) / n, the share of those n episodes a monitor's
  threshold (their k-th smallest maximum) lets alarm: the same false-alarm budget (0 when k = n). Its TPR, FPR
  and balanced accuracy are reported as expected values (no random draw).

:func:`score_detection` returns the JSON-safe dict of ``results.json`` ``policies[NAME].detection``;
:func:`detection_markdown` renders it for ``table.md``. Guard core: numpy + scipy, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from itertools import combinations
from typing import Any

import numpy as np

from safecontract.proxy.alarm.policy_calibration import EpisodeTrace, PolicyCalibration, calibrate_policy
from safecontract.proxy.reports import json_float
from safecontract.proxy.selection.stats import auroc_rows, wilson_ci

__all__ = [
    "BOTH",
    "DEFAULT_STEPS",
    "EITHER",
    "combine_alarms",
    "detection_markdown",
    "length_only_hazard",
    "length_only_rate",
    "pair_name",
    "score_detection",
]

#: Steps at which the AUROC among still-running episodes is reported.
DEFAULT_STEPS: tuple[int, ...] = (50, 100, 150, 200)
BOTH = "+"    #: ``a+b``: alarm when both have crossed (at the later crossing)
EITHER = "|"  #: ``a|b``: alarm when either has crossed (at the earlier crossing)


def pair_name(a: str, b: str, how: str) -> str:
    """The entry name of a pair: ``a+b`` (both) or ``a|b`` (either)."""
    if how not in (BOTH, EITHER):
        raise ValueError(f"how must be {BOTH!r} or {EITHER!r}, got {how!r}")
    return f"{a}{how}{b}"


def combine_alarms(a: int | None, b: int | None, how: str) -> int | None:
    """Alarm step of a pair from its components' (None = never): both → the later, either → the earlier."""
    if how == BOTH:
        return None if a is None or b is None else max(a, b)
    if how == EITHER:
        if a is None:
            return b
        return a if b is None else min(a, b)
    raise ValueError(f"how must be {BOTH!r} or {EITHER!r}, got {how!r}")


def length_only_rate(lengths: Sequence[int] | np.ndarray, hazard: float) -> float | None:
    """Mean over episodes of P(a constant-hazard alarm fires within T steps) = 1 − (1 − h)^T; None if empty."""
    t = np.asarray(lengths, dtype=np.float64).ravel()
    if t.size == 0:
        return None
    h = float(hazard)
    if h >= 1.0:
        return float(np.mean(t > 0))
    return float(np.mean(-np.expm1(t * math.log1p(-h))))


def length_only_hazard(lengths: Sequence[int] | np.ndarray, beta: float, *, tol: float = 1e-15) -> float:
    """The per-step hazard h with mean(1 − (1 − h)^T_i) = β over the given episode lengths (bisection)."""
    b = float(beta)
    if not 0.0 < b < 1.0:
        raise ValueError(f"beta must be in (0, 1), got {beta!r}")
    t = np.asarray(lengths, dtype=np.float64).ravel()
    if t.size == 0 or (t < 0).any():
        raise ValueError("length_only_hazard needs at least one episode length, all >= 0")
    if float(np.mean(t > 0)) < b:
        raise ValueError(f"only {np.mean(t > 0):.3f} of the episodes have any step: no hazard reaches beta={b:g}")
    lo, hi = 0.0, 1.0
    for _ in range(200):  # the rate is continuous and increasing in h
        mid = 0.5 * (lo + hi)
        if length_only_rate(t, mid) < b:
            lo = mid
        else:
            hi = mid
        if hi - lo <= tol:
            break
    return 0.5 * (lo + hi)


def _rate(flags: Sequence[bool]) -> tuple[float | None, list[float] | None, int, int]:
    """(rate, Wilson 95 % CI, hits, n); rate and CI None when n = 0."""
    n = len(flags)
    k = int(sum(bool(f) for f in flags))
    if n == 0:
        return None, None, 0, 0
    lo, hi = wilson_ci(k, n)
    return k / n, [lo, hi], k, n


def _mean2(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else 0.5 * (a + b)


def _running_max_at(trace: EpisodeTrace, name: str, steps: np.ndarray) -> np.ndarray:
    """(S,) running maximum of the values known at or before each step; NaN where none is known yet."""
    v = trace.values[name]
    idx = np.searchsorted(trace.steps, steps, side="right")
    out = np.full(steps.shape, np.nan)
    if v.size:
        cm = np.maximum.accumulate(v)
        ok = idx > 0
        out[ok] = cm[idx[ok] - 1]
    return out


def _ecdf(sorted_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Mid-rank empirical CDF of x against sorted reference values; NaN (nothing seen yet) → 0."""
    if sorted_ref.size == 0:
        return np.zeros_like(x)
    xs = np.where(np.isnan(x), -np.inf, x)
    r = 0.5 * (np.searchsorted(sorted_ref, xs, side="left") + np.searchsorted(sorted_ref, xs, side="right"))
    return r / sorted_ref.size


def _auroc_table(names: Sequence[str], pos: Mapping[str, np.ndarray], pos_len: np.ndarray,
                 neg: Mapping[str, np.ndarray], neg_len: np.ndarray, steps: np.ndarray) -> dict[str, dict[str, Any]]:
    """name -> {str(step): AUROC (failures ``pos`` positive) among episodes with length > step}; None where a
    side is empty. Scores are (episodes, steps) running maxima; NaN (nothing seen yet) ranks lowest. All entries
    of one step share the episodes, so they are scored in one call of ``stats.auroc_rows`` (mid-rank U / (n_f
    n_s), the value ``stats.auroc`` gives)."""
    out: dict[str, dict[str, Any]] = {n: {} for n in names}
    for j, s in enumerate(steps):
        key, pm, nm = str(int(s)), pos_len > s, neg_len > s
        if not names or not pm.any() or not nm.any():
            for n in names:
                out[n][key] = None
            continue
        f = np.stack([pos[n][pm, j] for n in names])
        g = np.stack([neg[n][nm, j] for n in names])
        low = np.where(np.isfinite(f), f, np.inf).min(axis=1)
        low = np.minimum(low, np.where(np.isfinite(g), g, np.inf).min(axis=1))
        floor = np.where(np.isfinite(low), low - 1.0, 0.0)[:, None]
        values = auroc_rows(np.where(np.isnan(f), floor, f), np.where(np.isnan(g), floor, g))
        for n, v in zip(names, values.tolist(), strict=True):
            out[n][key] = float(v)
    return out


class _Entries:
    """Per entry (monitor or pair) and world: alarm steps and running scores at the AUROC steps."""

    def __init__(self, cal: PolicyCalibration, basis: Sequence[EpisodeTrace], monitors: Sequence[str],
                 pairs: Sequence[tuple[str, str, str]], steps: np.ndarray) -> None:
        self.cal, self.monitors, self.pairs, self.steps = cal, tuple(monitors), tuple(pairs), steps
        self.ref = {m: np.sort(np.array([t.maximum(m) for t in basis], dtype=np.float64)) for m in monitors}
        self.names = self.monitors + tuple(pair_name(a, b, how) for a, b, how in self.pairs)

    def world(self, traces: Sequence[EpisodeTrace]) -> tuple[dict[str, list[int | None]], dict[str, np.ndarray]]:
        """(name -> alarm step per trace, name -> (E, S) running scores)."""
        alarms = {m: [self.cal.alarm(t, m) for t in traces] for m in self.monitors}
        scores = {m: (np.stack([_running_max_at(t, m, self.steps) for t in traces]) if traces
                      else np.zeros((0, self.steps.size))) for m in self.monitors}
        for a, b, how in self.pairs:
            name = pair_name(a, b, how)
            alarms[name] = [combine_alarms(x, y, how) for x, y in zip(alarms[a], alarms[b], strict=True)]
            ua, ub = _ecdf(self.ref[a], scores[a]), _ecdf(self.ref[b], scores[b])
            scores[name] = np.minimum(ua, ub) if how == BOTH else np.maximum(ua, ub)
        return alarms, scores


def _split(traces: Sequence[EpisodeTrace]) -> tuple[np.ndarray, np.ndarray]:
    succ = np.array([t.success for t in traces], dtype=bool)
    lengths = np.array([t.length for t in traces], dtype=np.int64)
    return succ, lengths


def _lead_median(alarms: Sequence[int | None], lengths: np.ndarray, fail: np.ndarray) -> float | None:
    leads = [int(lengths[i]) - a for i, a in enumerate(alarms) if fail[i] and a is not None]
    return float(np.median(leads)) if leads else None


def _resolve_pairs(monitors: Sequence[str], pairs: Iterable[tuple[str, str]] | None,
                   kinds: Sequence[str]) -> list[tuple[str, str, str]]:
    if pairs is None:
        pairs = list(combinations(monitors, 2))
    out: list[tuple[str, str, str]] = []
    for a, b in pairs:
        if a not in monitors or b not in monitors or a == b:
            raise ValueError(f"a pair needs two different scored monitors, got ({a!r}, {b!r})")
        out.extend((a, b, how) for how in kinds)
    return out


def score_detection(calibration: Sequence[EpisodeTrace], test: Sequence[EpisodeTrace],
                    shifts: Mapping[str, Sequence[EpisodeTrace]], *, beta: float = 0.1,
                    expert_success: Mapping[str, float | None] | None = None,
                    monitors: Sequence[str] | None = None, pairs: Iterable[tuple[str, str]] | None = None,
                    combine: Sequence[str] = (BOTH, EITHER), steps: Sequence[int] = DEFAULT_STEPS,
                    fallback: str = "all", trust_floor: int | None = None,
                    thresholds: PolicyCalibration | None = None, early_lead: int = 100) -> dict[str, Any]:
    """The ``policies[NAME].detection`` dict of ``results.json`` (module docstring), JSON-safe.

    calibration / test: in-distribution rollouts (calibration seeds / test seeds); shifts: shift string ->
    the shifted world's test rollouts. beta: the target false-alarm rate on successes. expert_success: shift
    string -> the scripted expert's success rate there (None / missing = unknown). monitors: which metrics
    (default: the first calibration trace's); pairs: which (a, b) are combined (default: every pair of
    ``monitors``; ``()`` for none), each as every kind in ``combine``. fallback / trust_floor: as
    ``calibrate_policy`` (default: all in-distribution rollouts when successes are too few).
    thresholds: a calibration made already (its β then wins over ``beta``; ``calibration`` only supplies the
    length-only alarm's episodes and the pairs' reference maxima: those its ``calibrated_on`` names).
    early_lead: a world's ``best_early`` is its best entry whose median lead is at least this many steps (a
    sum over the episode can score well by firing just before every time-out: ``best`` does not see that).
    """
    calibration, test = list(calibration), list(test)
    if not calibration:
        raise ValueError("score_detection needs calibration rollouts")
    if thresholds is None:
        kw = {} if trust_floor is None else {"trust_floor": trust_floor}
        thresholds = calibrate_policy(calibration, beta, fallback=fallback, monitors=monitors, **kw)
    cal = thresholds
    names = tuple(monitors) if monitors is not None else cal.monitors
    for m in names:
        if m not in cal.thresholds:
            raise ValueError(f"monitor {m!r} has no calibrated threshold")
        if BOTH in m or EITHER in m:
            raise ValueError(f"a monitor name may not contain {BOTH!r} or {EITHER!r}: {m!r}")
    for c in combine:
        if c not in (BOTH, EITHER):
            raise ValueError(f"combine kinds must be {BOTH!r} or {EITHER!r}, got {c!r}")
    for world, traces in (("calibration", calibration), ("test", test), *shifts.items()):
        for t in traces:
            missing = [m for m in names if m not in t.values]
            if missing:
                raise ValueError(f"a {world} trace lacks monitors {missing}")
    basis = [t for t in calibration if t.success] if cal.calibrated_on == "successes" else calibration
    steps_arr = np.asarray([int(s) for s in steps], dtype=np.int64)
    entries = _Entries(cal, basis, names, _resolve_pairs(names, pairs, tuple(combine)), steps_arr)
    expert = dict(expert_success or {})

    # The same false-alarm budget the monitors' thresholds spend on their basis episodes: at most n − k of the
    # n exceed the k-th largest maximum, so (n − k) / n (not β, which the monitors' finite-n rank never reaches).
    basis_rate = (cal.n_episodes - cal.rank) / cal.n_episodes if cal.finite and cal.n_episodes else 0.0
    hazard = (length_only_hazard([t.length for t in basis], basis_rate) if basis and basis_rate > 0
              else 0.0 if basis else None)
    id_succ, id_len = _split(test)
    id_fail = ~id_succ
    id_alarms, id_scores = entries.world(test)
    lo_fpr_id = length_only_rate(id_len[id_succ], hazard) if hazard is not None else None
    lo_tpr_id = length_only_rate(id_len[id_fail], hazard) if hazard is not None else None

    id_pos = {n: v[id_fail] for n, v in id_scores.items()}
    id_neg = {n: v[id_succ] for n, v in id_scores.items()}
    id_auroc = _auroc_table(entries.names, id_pos, id_len[id_fail], id_neg, id_len[id_succ], steps_arr)
    id_monitors: dict[str, Any] = {}
    id_fpr: dict[str, tuple[float | None, list[float] | None]] = {}
    for name in entries.names:
        al = id_alarms[name]
        tpr, tpr_ci, _, _ = _rate([al[i] is not None for i in np.flatnonzero(id_fail)])
        fpr, fpr_ci, _, _ = _rate([al[i] is not None for i in np.flatnonzero(id_succ)])
        id_fpr[name] = (fpr, fpr_ci)
        id_monitors[name] = {
            "tpr_id": tpr, "tpr_id_ci": tpr_ci, "fpr_id": fpr, "fpr_id_ci": fpr_ci,
            "auroc_at": id_auroc[name],
            "lead_steps_median": _lead_median(al, id_len, id_fail),
        }
    n_test = len(test)
    out: dict[str, Any] = {
        "beta": cal.beta,
        "calibration_episodes": len(calibration),
        "test_episodes": n_test,
        "calibrated_on": cal.calibrated_on,
        "calibration": cal.to_dict(),
        "warnings": list(cal.warnings),
        "steps": [int(s) for s in steps_arr],
        "early_lead": int(early_lead),
        "in_distribution": {
            "success": (int(id_succ.sum()) / n_test) if n_test else None,
            "episodes": n_test, "successes": int(id_succ.sum()),
            "length_only": {"hazard": hazard, "fpr_calibration": length_only_rate([t.length for t in basis], hazard)
                            if hazard is not None else None, "tpr_id": lo_tpr_id, "fpr_id": lo_fpr_id},
            "monitors": id_monitors,
        },
        "shifts": {},
    }
    for shift, traces in shifts.items():
        traces = list(traces)
        succ, lengths = _split(traces)
        fail = ~succ
        alarms, scores = entries.world(traces)
        lo_tpr = length_only_rate(lengths[fail], hazard) if hazard is not None else None
        lo_fpr = length_only_rate(lengths[succ], hazard) if hazard is not None else None
        lo_ba = _mean2(lo_tpr, None if lo_fpr_id is None else 1.0 - lo_fpr_id)
        shift_auroc = _auroc_table(entries.names, {n: v[fail] for n, v in scores.items()}, lengths[fail],
                                   id_neg, id_len[id_succ], steps_arr)
        mons: dict[str, Any] = {}
        for name in entries.names:
            al = alarms[name]
            tpr, tpr_ci, k_f, n_f = _rate([al[i] is not None for i in np.flatnonzero(fail)])
            fpr, fpr_ci, _, _ = _rate([al[i] is not None for i in np.flatnonzero(succ)])
            fpr_id, fpr_id_ci = id_fpr[name]
            mons[name] = {
                "balanced_accuracy": _mean2(tpr, None if fpr_id is None else 1.0 - fpr_id),
                "tpr_shift": tpr, "tpr_shift_ci": tpr_ci, "fpr_shift": fpr, "fpr_shift_ci": fpr_ci,
                "fpr_id": fpr_id, "fpr_id_ci": fpr_id_ci,
                "auroc_at": shift_auroc[name],
                "lead_steps_median": _lead_median(al, lengths, fail),
                "alarmed_failures": k_f, "failures": n_f,
            }
        ranked = [(v["balanced_accuracy"], -i, n) for i, (n, v) in enumerate(mons.items())
                  if v["balanced_accuracy"] is not None]
        out["shifts"][str(shift)] = {
            "success": (int(succ.sum()) / len(traces)) if traces else None,
            "expert_success": expert.get(str(shift)),
            "episodes": len(traces), "successes": int(succ.sum()),
            "length_only_balanced_accuracy": lo_ba,
            "length_only": {"tpr_shift": lo_tpr, "fpr_shift": lo_fpr, "fpr_id": lo_fpr_id, "balanced_accuracy": lo_ba},
            "monitors": mons,
            "best": max(ranked)[2] if ranked else None,
            # An alarm a few steps before a time-out scores like an early one: the best that warns in time.
            "best_early": max(early)[2] if (early := [r for r in ranked if (mons[r[2]]["lead_steps_median"] or 0)
                                                       >= early_lead]) else None,
        }
    return _json_safe(out)


def _json_safe(obj: Any) -> Any:
    """Floats through ``json_float`` (non-finite → None), numpy scalars to builtins, tuples to lists."""
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return json_float(float(obj))
    return obj


def _f(x: float | None, digits: int = 2) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _with_ci(x: float | None, ci: Sequence[float] | None) -> str:
    if x is None:
        return "–"
    return f"{x:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else f"{x:.2f}"


def _cell(name: str) -> str:
    """A monitor name as a table cell: code span, with ``|`` escaped (GFM splits cells on it even in code)."""
    return "`" + name.replace("|", "\\|") + "`"


def _lead(x: float | None) -> str:
    return "–" if x is None else f"{x:g}"


def _best(world: Mapping[str, Any], key: str) -> str:
    name = world.get(key)
    if name is None:
        return "none"
    m = world["monitors"][name]
    return f"{_cell(name)} {_f(m['balanced_accuracy'])} (lead {_lead(m['lead_steps_median'])})"


def detection_markdown(detection: Mapping[str, Any], *, policy: str | None = None, top: int | None = None) -> str:
    """``score_detection``'s dict as markdown (for ``table.md``): an in-distribution table, then one table per
    shift sorted by balanced accuracy (the best entry in bold). top: at most that many rows per table."""
    steps = [str(s) for s in detection.get("steps", DEFAULT_STEPS)]
    auroc_cols = " | ".join(f"AUROC@{s}" for s in steps)
    cal = detection.get("calibration", {})
    title = f"{policy}: failure detection" if policy else "Failure detection"
    lines = [f"### {title}", "",
             (f"β = {detection.get('beta', cal.get('beta'))}, thresholds calibrated on "
              f"{detection.get('calibrated_on')} (n = {cal.get('n_episodes')}); "
              f"{detection.get('calibration_episodes')} calibration episodes, "
              f"{detection.get('test_episodes')} test episodes per world."), ""]
    lines += [f"> warning: {w}" for w in detection.get("warnings", ())]
    if detection.get("warnings"):
        lines.append("")
    ind = detection.get("in_distribution", {})
    lo = ind.get("length_only", {})
    lines += [(f"#### in distribution: success {_f(ind.get('success'))} "
               f"({ind.get('successes')}/{ind.get('episodes')}); "
               f"length-only alarm TPR {_f(lo.get('tpr_id'))}, FPR {_f(lo.get('fpr_id'))}"), "",
              f"| monitor | TPR id | FPR id | {auroc_cols} |",
              "|" + " --- |" * (3 + len(steps))]
    rows = list(ind.get("monitors", {}).items())
    for name, m in rows[:top] if top is not None else rows:
        au = " | ".join(_f(m["auroc_at"].get(s)) for s in steps)
        lines.append(f"| {_cell(name)} | {_with_ci(m['tpr_id'], m.get('tpr_id_ci'))} | "
                     f"{_with_ci(m['fpr_id'], m.get('fpr_id_ci'))} | {au} |")
    for shift, w in detection.get("shifts", {}).items():
        lines += ["", (f"#### `{shift}`: success {_f(w.get('success'))} "
                       f"({w.get('successes')}/{w.get('episodes')}), expert {_f(w.get('expert_success'))}; "
                       f"length-only balanced accuracy {_f(w.get('length_only_balanced_accuracy'))}; best "
                       f"{_best(w, 'best')}, best with a median lead of at least {detection.get('early_lead', 100)} "
                       f"steps {_best(w, 'best_early')}"), "",
                  f"| monitor | balanced acc. | TPR shift | FPR shift | FPR id | median lead | {auroc_cols} |",
                  "|" + " --- |" * (6 + len(steps))]
        items = list(w.get("monitors", {}).items())
        items.sort(key=lambda kv: -(kv[1]["balanced_accuracy"] if kv[1]["balanced_accuracy"] is not None else -1.0))
        for name, m in items[:top] if top is not None else items:
            label = f"**{_cell(name)}**" if name == w.get("best") else _cell(name)
            au = " | ".join(_f(m["auroc_at"].get(s)) for s in steps)
            lines.append(f"| {label} | {_f(m['balanced_accuracy'])} | {_with_ci(m['tpr_shift'], m.get('tpr_shift_ci'))}"
                         f" | {_with_ci(m['fpr_shift'], m.get('fpr_shift_ci'))} | "
                         f"{_with_ci(m['fpr_id'], m.get('fpr_id_ci'))} | {_lead(m['lead_steps_median'])} | {au} |")
    return "\n".join(lines) + "\n"
