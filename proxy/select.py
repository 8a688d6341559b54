"""Monitor selection: rank per-episode metrics by how well they separate failed from successful episodes.

``select_monitors(body)`` implements POST /v1/monitors/select (architecture.md). Body::

    {"episodes": [{"success": bool, "actions": [[...], ...]} | {"success": bool, "metrics": {name: number}}, ...],
     "config": {...MonitorConfig fields, or "task": "pusht" | "aloha"},      # optional, for "actions"
     "bootstrap": {"resamples": 2000, "seed": 0, "scheme": "stratified"},     # optional
     "alpha": 0.05}                                                           # optional, family-wise level

An episode may carry ``actions`` (metrics are then computed with ``episode_metrics``), ``metrics`` (precomputed,
higher = more failure-like), or both (extra metrics beside the computed ones; a name in both is an error).

Response: ``n_success``, ``n_failure``, ``monitors`` {name: {auroc, ci95, p_value, p_holm, n, n_failure,
n_success, constant}}, ``ranking`` (monitor names, best first), ``baselines`` (``episode_length``, same fields,
never ranked or recommended), ``recommended`` {primary, secondary, avoid}, ``excluded`` {name: reason},
``warnings`` [str], ``settings``.

Multiple comparisons: Holm's correction over every ranked monitor of the request (the baseline excluded).

Recommendation rule (every ranked monitor lands in exactly one list):
  - *qualified* = Holm-adjusted p < alpha **and** CI lower bound > 0.5;
  - ``primary``   = qualified monitors whose AUROC is within ``TOP_GROUP_MARGIN`` (0.05) of the best qualified one;
  - ``secondary`` = the other qualified monitors;
  - ``avoid``     = the rest: CI includes 0.5 or lies below it, not Holm-significant, or constant.

Refusals: fewer than ``MIN_PER_CLASS`` (5) successes or failures in the body raises ValueError (the REST layer
answers 422): an AUROC from 4 episodes is noise. A metric with fewer than 5 usable values in a class is excluded
with a warning, not ranked. The length confound: failures are often time-outs, so when ``episode_length`` alone
has an AUROC ≥ best monitor − 0.05 a loud warning says the ranking may measure episode length, not health.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from safecontract.proxy.monitors import BASELINE_METRICS, MonitorConfig, episode_metrics
from safecontract.proxy.stats import BOOTSTRAP_SCHEMES, auroc, bootstrap_auroc_ci, holm, mann_whitney_p

MIN_PER_CLASS = 5
TOP_GROUP_MARGIN = 0.05
LENGTH_CONFOUND_MARGIN = 0.05
MAX_RESAMPLES = 20_000   # bounds the work one request can ask for
_BODY_KEYS = {"episodes", "config", "bootstrap", "alpha"}
_EPISODE_KEYS = {"success", "actions", "metrics", "id", "seed", "steps"}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _parse_episode(i: int, ep: Any, config: MonitorConfig) -> tuple[bool, dict[str, float | None]]:
    """Validate one episode → (success, {metric: value or None when missing/non-finite})."""
    if not isinstance(ep, Mapping):
        raise ValueError(f"episodes[{i}] must be an object, got {type(ep).__name__}")
    unknown = set(ep) - _EPISODE_KEYS
    if unknown:
        raise ValueError(f"episodes[{i}] has unknown keys {sorted(unknown)}; allowed: {sorted(_EPISODE_KEYS)}")
    if "success" not in ep or not isinstance(ep["success"], bool):
        raise ValueError(f"episodes[{i}].success must be true or false")
    if "actions" not in ep and "metrics" not in ep:
        raise ValueError(f"episodes[{i}] needs 'actions' or 'metrics'")
    values: dict[str, float | None] = {}
    if "actions" in ep:
        acts = ep["actions"]
        if not isinstance(acts, list) or not acts or not all(isinstance(r, list) for r in acts):
            raise ValueError(f"episodes[{i}].actions must be a non-empty list of rows (T x D)")
        if not all(_is_number(v) for r in acts for v in r):
            raise ValueError(f"episodes[{i}].actions must contain only numbers")
        width = {len(r) for r in acts}
        if len(width) != 1:
            raise ValueError(f"episodes[{i}].actions rows have different lengths {sorted(width)}")
        try:
            values.update(episode_metrics(np.asarray(acts, dtype=np.float64), config))
        except ValueError as e:
            raise ValueError(f"episodes[{i}].actions: {e}") from None
    if "metrics" in ep:
        mets = ep["metrics"]
        if not isinstance(mets, Mapping) or not mets:
            raise ValueError(f"episodes[{i}].metrics must be a non-empty object")
        for name, v in mets.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"episodes[{i}].metrics keys must be non-empty strings")
            if name in values:
                raise ValueError(f"episodes[{i}]: metric {name!r} is both computed from actions and given")
            if v is None:
                values[name] = None
            elif _is_number(v):
                values[name] = float(v) if math.isfinite(float(v)) else None
            else:
                raise ValueError(f"episodes[{i}].metrics[{name!r}] must be a number or null, got {v!r}")
    return ep["success"], values


def _parse_options(body: Mapping[str, Any]) -> tuple[MonitorConfig, int, int, str, float]:
    config = MonitorConfig() if body.get("config") is None else MonitorConfig.from_dict(body["config"])
    boot = body.get("bootstrap") or {}
    if not isinstance(boot, Mapping):
        raise ValueError("bootstrap must be an object {resamples, seed, scheme}")
    unknown = set(boot) - {"resamples", "seed", "scheme"}
    if unknown:
        raise ValueError(f"bootstrap has unknown keys {sorted(unknown)}")
    resamples = boot.get("resamples", 2000)
    seed = boot.get("seed", 0)
    scheme = boot.get("scheme", "stratified")
    if not isinstance(resamples, int) or isinstance(resamples, bool) or not 100 <= resamples <= MAX_RESAMPLES:
        raise ValueError(f"bootstrap.resamples must be an integer in [100, {MAX_RESAMPLES}], got {resamples!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"bootstrap.seed must be a non-negative integer, got {seed!r}")
    if scheme not in BOOTSTRAP_SCHEMES:
        raise ValueError(f"bootstrap.scheme must be one of {list(BOOTSTRAP_SCHEMES)}, got {scheme!r}")
    alpha = body.get("alpha", 0.05)
    if not _is_number(alpha) or not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be a number in (0, 1), got {alpha!r}")
    return config, resamples, seed, scheme, float(alpha)


def _evaluate(fail: np.ndarray, succ: np.ndarray, resamples: int, seed: int, scheme: str) -> dict[str, Any]:
    constant = bool(np.ptp(np.concatenate((fail, succ))) == 0)
    lo, hi = bootstrap_auroc_ci(fail, succ, resamples=resamples, seed=seed, scheme=scheme)
    return {"auroc": auroc(fail, succ), "ci95": [lo, hi], "p_value": mann_whitney_p(fail, succ),
            "n": int(fail.size + succ.size), "n_failure": int(fail.size), "n_success": int(succ.size),
            "constant": constant}


def select_monitors(body: dict) -> dict:
    """Rank monitors by AUROC (failure = positive) with bootstrap CIs, Holm-corrected p-values, a recommendation
    and warnings. See the module docstring for the body, the response and the rule. Raises ValueError on an
    invalid body or fewer than 5 episodes in a class. The response is JSON-safe (builtins only).
    """
    if not isinstance(body, Mapping):
        raise ValueError(f"body must be an object, got {type(body).__name__}")
    unknown = set(body) - _BODY_KEYS
    if unknown:
        raise ValueError(f"unknown body keys {sorted(unknown)}; allowed: {sorted(_BODY_KEYS)}")
    episodes = body.get("episodes")
    if not isinstance(episodes, list) or not episodes:
        raise ValueError("episodes must be a non-empty list")
    config, resamples, seed, scheme, alpha = _parse_options(body)

    labels: list[bool] = []
    rows: list[dict[str, float | None]] = []
    dims: set[int] = set()
    for i, ep in enumerate(episodes):
        ok, vals = _parse_episode(i, ep, config)
        labels.append(ok)
        rows.append(vals)
        if isinstance(ep, Mapping) and "actions" in ep:
            dims.add(len(ep["actions"][0]))
    if len(dims) > 1:
        raise ValueError(f"episodes' actions have different joint counts {sorted(dims)}")
    y = np.array(labels)
    n_succ, n_fail = int(y.sum()), int((~y).sum())
    if n_succ < MIN_PER_CLASS or n_fail < MIN_PER_CLASS:
        raise ValueError(f"need at least {MIN_PER_CLASS} successful and {MIN_PER_CLASS} failed episodes, "
                         f"got {n_succ} successes and {n_fail} failures")

    names = sorted({k for r in rows for k in r})
    warnings: list[str] = []
    excluded: dict[str, str] = {}
    results: dict[str, dict[str, Any]] = {}
    for name in names:
        col = np.array([np.nan if r.get(name) is None else r[name] for r in rows], dtype=np.float64)
        usable = np.isfinite(col)
        n_missing = int((~usable).sum())
        fail, succ = col[usable & ~y], col[usable & y]
        if fail.size < MIN_PER_CLASS or succ.size < MIN_PER_CLASS:
            excluded[name] = (f"only {fail.size} failed / {succ.size} successful episodes have a value "
                              f"(need {MIN_PER_CLASS} each)")
            warnings.append(f"metric {name!r} excluded: {excluded[name]}")
            continue
        if n_missing:
            warnings.append(f"metric {name!r} is missing or non-finite in {n_missing} of {len(rows)} episodes; "
                            f"its AUROC uses the other {int(usable.sum())}")
        results[name] = _evaluate(fail, succ, resamples, seed, scheme)
        if results[name]["constant"]:
            warnings.append(f"metric {name!r} is constant over all episodes (AUROC 0.5, no information)")

    baselines = {k: results.pop(k) for k in BASELINE_METRICS if k in results}
    monitors = results
    if monitors:
        adj = holm([m["p_value"] for m in monitors.values()])
        for m, pa in zip(monitors.values(), adj, strict=True):
            m["p_holm"] = float(pa)
    for b in baselines.values():
        b["p_holm"] = b["p_value"]  # a single baseline test: nothing to correct
    ranking = sorted(monitors, key=lambda k: (-monitors[k]["auroc"], -monitors[k]["ci95"][0], k))

    qualified = [k for k in ranking
                 if monitors[k]["p_holm"] < alpha and monitors[k]["ci95"][0] > 0.5 and not monitors[k]["constant"]]
    top = monitors[qualified[0]]["auroc"] if qualified else math.nan
    primary = [k for k in qualified if monitors[k]["auroc"] >= top - TOP_GROUP_MARGIN]
    secondary = [k for k in qualified if k not in primary]
    avoid = [k for k in ranking if k not in qualified]

    if not monitors:
        warnings.append("no monitor metric could be evaluated")
    elif not qualified:
        warnings.append(f"no monitor separates failures from successes (Holm-adjusted p < {alpha} with a CI "
                        f"above 0.5); nothing is recommended")
    below = [k for k in ranking if monitors[k]["ci95"][1] < 0.5]
    if below:
        warnings.append("below chance (CI entirely under 0.5, i.e. these are LOWER in failed episodes): "
                        + ", ".join(below))
    if "episode_length" in baselines and monitors:
        best = ranking[0]
        la, ba = baselines["episode_length"]["auroc"], monitors[best]["auroc"]
        if la >= ba - LENGTH_CONFOUND_MARGIN:
            warnings.append(
                f"LENGTH CONFOUND: episode length alone predicts failure (AUROC {la:.3f}) about as well as or "
                f"better than the best monitor {best!r} (AUROC {ba:.3f}). Failed episodes are probably time-outs, "
                f"so count- and sum-type metrics (total_variation, velocity_violations, jerk_violations) rank by "
                f"length; prefer length-normalised metrics (total_variation_per_step, velocity_violation_rate, "
                f"jerk_violation_rate) and compare on length-matched or fixed-prefix episodes.")
    elif monitors:
        warnings.append("episode_length not available: the length confound (failure = time-out) was not checked")

    return {
        "n_success": n_succ,
        "n_failure": n_fail,
        "monitors": {k: monitors[k] for k in ranking},
        "ranking": ranking,
        "baselines": baselines,
        "recommended": {"primary": primary, "secondary": secondary, "avoid": avoid},
        "excluded": excluded,
        "warnings": warnings,
        "settings": {"alpha": alpha, "bootstrap": {"resamples": resamples, "seed": seed, "scheme": scheme},
                     "min_per_class": MIN_PER_CLASS, "config": config.to_dict()},
    }


def format_ranking_table(response: Mapping[str, Any]) -> str:
    """A plain-text aligned table of a ``select_monitors`` response (for the CLI)."""
    rec = response.get("recommended", {})
    role = {k: r for r in ("primary", "secondary", "avoid") for k in rec.get(r, [])}
    header = ("rank", "monitor", "AUROC", "95% CI", "p", "p_holm", "n", "use")
    lines: list[tuple[str, ...]] = []

    def row(rank: str, name: str, m: Mapping[str, Any], use: str) -> tuple[str, ...]:
        lo, hi = m["ci95"]
        return (rank, name, f"{m['auroc']:.3f}", f"[{lo:.2f}, {hi:.2f}]", f"{m['p_value']:.2g}",
                f"{m['p_holm']:.2g}", str(m["n"]), use)

    for i, name in enumerate(response.get("ranking", []), 1):
        lines.append(row(str(i), name, response["monitors"][name], role.get(name, "")))
    for name, m in response.get("baselines", {}).items():
        lines.append(row("-", name, m, "baseline"))
    widths = [max(len(h), *(len(r[c]) for r in lines)) if lines else len(h) for c, h in enumerate(header)]
    numeric = {2, 4, 5, 6}

    def fmt(r: tuple[str, ...]) -> str:
        cells = enumerate(zip(r, widths, strict=True))
        return "  ".join(v.rjust(w) if c in numeric else v.ljust(w) for c, (v, w) in cells).rstrip()

    out = [f"episodes: {response.get('n_success', 0)} success, {response.get('n_failure', 0)} failure",
           fmt(header), fmt(tuple("-" * w for w in widths))]
    out += [fmt(r) for r in lines]
    for w in response.get("warnings", []):
        out.append(f"WARNING: {w}")
    return "\n".join(out)
