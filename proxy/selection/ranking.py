"""Monitor selection: rank per-episode metrics by how well they separate failed from successful episodes.

``select_monitors(body)`` implements POST /v1/monitors/select (architecture.md; JSON schema: schema.py). Body::

    {"episodes": [{"success": bool, "actions": [[...], ...]}                        # executed steps (T, D)
                  | {"success": bool, "chunks": [[[...], ...], ...],                # raw chunks (H_i, D)
                     "executed": [K_i, ...], "states": [[...] | null, ...], "received_at": [s, ...]}
                  | {"success": bool, "metrics": {name: number}}, ...],
     "config": {...MonitorConfig fields, or "task": "pusht" | "aloha"},      # optional, for recorded actions
     "bootstrap": {"resamples": 2000, "seed": 0, "scheme": "stratified"},     # optional
     "alpha": 0.05}                                                           # optional, family-wise level

An episode may carry recorded actions, ``metrics`` (precomputed, higher = more failure-like), or both (extra
metrics beside the computed ones; a name in both is an error). Recorded actions come in one of two forms, and
every registered monitor family (``safecontract.proxy.monitors.base``) whose ``needs`` the record covers is
computed from them by ``offline_metrics``:

- ``actions``: the executed steps only (the paper's data, data/paper_table1/). They become one chunk whose
  raw rows are those steps, all executed (K = H = T): no chunk boundaries, tails, states or times.
- ``chunks``: what the proxy saw, chunk by chunk (record ``chunks``). With ``executed`` (K_i per chunk,
  1 <= K_i <= H_i) each chunk is the whole raw chunk the policy sent, its unexecuted tail ``raw[K_i:]``
  included (record ``tail``); without it each chunk holds only its executed steps (K_i = H_i, tails not
  recorded: a robot's run folder). ``states`` (the observed state per chunk, null where the observation had
  none; record ``state``) and ``received_at`` (arrival per chunk, seconds; record ``timing``) are optional, as
  is ``samples`` (sample dispersion: per chunk the N samples the proxy got for its observation, each (H_s, D) rows
  or null where missing, the first the robot's chunk; null for a chunk without; record ``samples``).

A family whose ``needs`` an episode's record does not cover is not computed from invented data: its metrics
are missing for that episode, and ``excluded`` says which records they need when too few episodes have them.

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

from safecontract.proxy.monitors.action_stream import BASELINE_METRICS
from safecontract.proxy.monitors.base import ChunkView, families, families_for, offline_metrics
from safecontract.proxy.monitors.config import MonitorConfig
from safecontract.proxy.selection.schema import BOOTSTRAP_SCHEMES, MAX_RESAMPLES
from safecontract.proxy.selection.stats import auroc, bootstrap_auroc_ci, holm, mann_whitney_p

MIN_PER_CLASS = 5
TOP_GROUP_MARGIN = 0.05
LENGTH_CONFOUND_MARGIN = 0.05
_BODY_KEYS = {"episodes", "config", "bootstrap", "alpha"}
_RECORD_KEYS = {"actions", "chunks", "executed", "states", "received_at", "observations", "samples"}
#: At most this many numbers per chunk's observation (state vectors; never camera frames).
MAX_OBSERVATION_NUMBERS = 4096
#: At most this many numbers per chunk's sample set (N samples of H x D: 16 x 256 x 16 at most).
MAX_SAMPLE_NUMBERS = 65_536
_EPISODE_KEYS = {"success", "metrics", "id", "seed", "steps"} | _RECORD_KEYS


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _rows(where: str, rows: Any, what: str) -> np.ndarray:
    """A JSON list of equal-width number rows → finite float64 (N, D), or ValueError naming ``where``."""
    if not isinstance(rows, list) or not rows or not all(isinstance(r, list) for r in rows):
        raise ValueError(f"{where} must be a non-empty list of rows ({what})")
    if not all(_is_number(v) for r in rows for v in r):
        raise ValueError(f"{where} must contain only numbers")
    width = {len(r) for r in rows}
    if len(width) != 1:
        raise ValueError(f"{where} rows have different lengths {sorted(width)}")
    if 0 in width:
        raise ValueError(f"{where} rows must have at least one joint (D >= 1)")
    try:
        a = np.asarray(rows, dtype=np.float64)
    except OverflowError:   # an integer beyond float64
        raise ValueError(f"{where} contains a number too large for float64") from None
    if not np.isfinite(a).all():
        raise ValueError(f"{where} contains NaN or Inf")
    return a


def _per_chunk(i: int, ep: Mapping[str, Any], key: str, n: int) -> list[Any] | None:
    v = ep.get(key)
    if v is None:
        return None
    if not isinstance(v, list) or len(v) != n:
        raise ValueError(f"episodes[{i}].{key} must be a list with one entry per chunk ({n})")
    return v


def recorded_chunks(i: int, ep: Mapping[str, Any]) -> tuple[list[ChunkView], frozenset[str]]:
    """An episode's recorded actions → (its ChunkViews, the records they carry: a subset of base.RECORDS)."""
    if "actions" in ep:
        if any(k in ep for k in _RECORD_KEYS - {"actions"}):
            raise ValueError(f"episodes[{i}]: 'actions' (executed steps) cannot come with chunk records; "
                             f"send 'chunks' (+ 'executed', 'states', 'received_at') instead")
        a = _rows(f"episodes[{i}].actions", ep["actions"], "T x D")
        return [ChunkView(a, a)], frozenset()
    chunks = ep["chunks"]
    if not isinstance(chunks, list) or not chunks:
        raise ValueError(f"episodes[{i}].chunks must be a non-empty list of chunks (H_i x D)")
    raws = [_rows(f"episodes[{i}].chunks[{c}]", rows, "H x D") for c, rows in enumerate(chunks)]
    if len({r.shape[1] for r in raws}) != 1:
        raise ValueError(f"episodes[{i}].chunks have different joint counts {sorted({r.shape[1] for r in raws})}")
    n = len(raws)
    records = {"chunks"}
    executed = _per_chunk(i, ep, "executed", n)
    if executed is None:
        ks = [r.shape[0] for r in raws]
    else:
        bad = [c for c, (k, r) in enumerate(zip(executed, raws, strict=True))
               if not _is_count(k) or not 1 <= k <= r.shape[0]]
        if bad:
            raise ValueError(f"episodes[{i}].executed[{bad[0]}] must be an integer in [1, H] = "
                             f"[1, {raws[bad[0]].shape[0]}], got {executed[bad[0]]!r}")
        ks = list(executed)
        records.add("tail")
    states: list[np.ndarray | None] = [None] * n
    given = _per_chunk(i, ep, "states", n)
    if given is not None:
        for c, v in enumerate(given):
            if v is not None:
                states[c] = _rows(f"episodes[{i}].states[{c}]", [v], "S")[0]
        if len({s.shape for s in states if s is not None}) > 1:
            raise ValueError(f"episodes[{i}].states have different lengths")
        records.add("state")
    observations: list[dict[str, np.ndarray] | None] = [None] * n
    given_obs = _per_chunk(i, ep, "observations", n)
    if given_obs is not None:
        for c, o in enumerate(given_obs):
            if o is None:
                continue
            if not isinstance(o, dict) or not all(isinstance(k, str) for k in o):
                raise ValueError(f"episodes[{i}].observations[{c}] must be an object {{key: [numbers]}} or null")
            obs = {k: _rows(f"episodes[{i}].observations[{c}].{k}", [v if isinstance(v, list) else [v]], "S")[0]
                   for k, v in o.items()}
            if sum(v.size for v in obs.values()) > MAX_OBSERVATION_NUMBERS:
                raise ValueError(f"episodes[{i}].observations[{c}] has more than {MAX_OBSERVATION_NUMBERS} numbers")
            observations[c] = obs
        records.add("observation")
    times: list[float | None] = [None] * n
    arrivals = _per_chunk(i, ep, "received_at", n)
    if arrivals is not None:
        times = _rows(f"episodes[{i}].received_at", [arrivals], "seconds")[0].tolist() if n else []
        records.add("timing")
    sample_sets = _sample_sets(i, ep, n, raws[0].shape[1])
    if sample_sets is not None:
        records.add("samples")
    views, step = [], 0
    for c, (raw, k) in enumerate(zip(raws, ks, strict=True)):
        views.append(ChunkView(raw[:k], raw, state=states[c], step_start=step, chunk_index=c, received_at=times[c],
                               observation=observations[c],
                               samples=None if sample_sets is None else sample_sets[c]))
        step += k
    return views, frozenset(records)


def _sample_sets(i: int, ep: Mapping[str, Any], n: int, dim: int) -> list[np.ndarray | None] | None:
    """``samples`` of a chunk record → per chunk an (N, H_s, D) float64 set (missing samples NaN) or None."""
    given = _per_chunk(i, ep, "samples", n)
    if given is None:
        return None
    out: list[np.ndarray | None] = []
    for c, chunk in enumerate(given):
        where = f"episodes[{i}].samples[{c}]"
        if chunk is None:
            out.append(None)
            continue
        if not isinstance(chunk, list) or not chunk:
            raise ValueError(f"{where} must be a non-empty list of samples (H x D rows, or null) or null")
        sets = [None if s is None else _rows(f"{where}[{j}]", s, "H x D") for j, s in enumerate(chunk)]
        shapes = {a.shape for a in sets if a is not None}
        if len(shapes) > 1 or any(sh[1] != dim for sh in shapes):
            raise ValueError(f"{where}: every sample must have the same (H, {dim}) shape, got {sorted(shapes)}")
        if not shapes:
            out.append(None)
            continue
        shape = shapes.pop()
        if len(sets) * shape[0] * shape[1] > MAX_SAMPLE_NUMBERS:
            raise ValueError(f"{where} has more than {MAX_SAMPLE_NUMBERS} numbers")
        out.append(np.stack([np.full(shape, np.nan) if a is None else a for a in sets]))
    return out


def _parse_episode(i: int, ep: Any, config: MonitorConfig) -> tuple[bool, dict[str, float | None], dict[str, str]]:
    """Validate one episode → (success, {metric: value or None when missing/non-finite},
    {metric: the records it needs that this episode does not carry})."""
    if not isinstance(ep, Mapping):
        raise ValueError(f"episodes[{i}] must be an object, got {type(ep).__name__}")
    unknown = set(ep) - _EPISODE_KEYS
    if unknown:
        raise ValueError(f"episodes[{i}] has unknown keys {sorted(unknown)}; allowed: {sorted(_EPISODE_KEYS)}")
    if "success" not in ep or not isinstance(ep["success"], bool):
        raise ValueError(f"episodes[{i}].success must be true or false")
    if "chunks" not in ep and any(k in ep for k in ("executed", "states", "received_at")):
        raise ValueError(f"episodes[{i}]: 'executed', 'states' and 'received_at' describe 'chunks', which it lacks")
    if "actions" not in ep and "chunks" not in ep and "metrics" not in ep:
        raise ValueError(f"episodes[{i}] needs 'actions' or 'metrics' (or the chunk records 'chunks')")
    values: dict[str, float | None] = {}
    lacking: dict[str, str] = {}
    if "actions" in ep or "chunks" in ep:
        views, records = recorded_chunks(i, ep)
        names = families_for(records)
        try:
            values.update(offline_metrics(views, config, families=names))
        except ValueError as e:
            raise ValueError(f"episodes[{i}]: {e}") from None
        for cls in families():
            if cls.name not in names:
                missing = ", ".join(sorted(cls.needs - records))
                lacking.update(dict.fromkeys(cls.metrics, missing))
    if "metrics" in ep:
        mets = ep["metrics"]
        if not isinstance(mets, Mapping) or not mets:
            raise ValueError(f"episodes[{i}].metrics must be a non-empty object")
        for name, v in mets.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"episodes[{i}].metrics keys must be non-empty strings")
            if name in values:
                raise ValueError(f"episodes[{i}]: metric {name!r} is both computed from actions and given")
            lacking.pop(name, None)
            if v is None:
                values[name] = None
            elif _is_number(v):
                values[name] = float(v) if math.isfinite(float(v)) else None
            else:
                raise ValueError(f"episodes[{i}].metrics[{name!r}] must be a number or null, got {v!r}")
    return ep["success"], values, lacking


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
    lacking: dict[str, dict[str, int]] = {}   # metric -> {records it needs: episodes without them}
    for i, ep in enumerate(episodes):
        ok, vals, missing = _parse_episode(i, ep, config)
        labels.append(ok)
        rows.append(vals)
        for name, records in missing.items():
            per = lacking.setdefault(name, {})
            per[records] = per.get(records, 0) + 1
        if "actions" in ep:
            dims.add(len(ep["actions"][0]))
        elif "chunks" in ep:
            dims.add(len(ep["chunks"][0][0]))
    if len(dims) > 1:
        raise ValueError(f"episodes' actions have different joint counts {sorted(dims)}")
    y = np.array(labels)
    n_succ, n_fail = int(y.sum()), int((~y).sum())
    if n_succ < MIN_PER_CLASS or n_fail < MIN_PER_CLASS:
        raise ValueError(f"need at least {MIN_PER_CLASS} successful and {MIN_PER_CLASS} failed episodes, "
                         f"got {n_succ} successes and {n_fail} failures")

    names = sorted({k for r in rows for k in r} | set(lacking))
    warnings: list[str] = []
    excluded: dict[str, str] = {}
    results: dict[str, dict[str, Any]] = {}
    for name in names:
        col = np.array([np.nan if r.get(name) is None else r[name] for r in rows], dtype=np.float64)
        usable = np.isfinite(col)
        n_missing = int((~usable).sum())
        fail, succ = col[usable & ~y], col[usable & y]
        why = "; ".join(f"it needs the records ({records}) that {n} of {len(rows)} episodes do not carry"
                        for records, n in sorted(lacking.get(name, {}).items()))
        if fail.size < MIN_PER_CLASS or succ.size < MIN_PER_CLASS:
            excluded[name] = (f"only {fail.size} failed / {succ.size} successful episodes have a value "
                              f"(need {MIN_PER_CLASS} each)" + (f": unavailable, {why}" if why else ""))
            warnings.append(f"metric {name!r} excluded: {excluded[name]}")
            continue
        if n_missing:
            warnings.append(f"metric {name!r} is missing or non-finite in {n_missing} of {len(rows)} episodes; "
                            f"its AUROC uses the other {int(usable.sum())}" + (f" ({why})" if why else ""))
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
