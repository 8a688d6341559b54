"""The run folder format: constants, reading records and arrays back, summaries, a selection body.

A run folder ``DIR`` (written by ``clients/runner.py``, format in its module docstring) holds
``DIR/run.json``, ``DIR/episodes.jsonl`` (one record per episode, the last record of an index wins)
and ``DIR/episodes/NNNNN.npz`` with ``raw_actions`` / ``executed_actions`` (T, D) in env units.
Everything here only reads; the runner and ``clients/episode.py`` write.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

INDEX_FILE = "episodes.jsonl"
CONFIG_FILE = "run.json"
EPISODE_DIR = "episodes"


def read_index(out_dir: str | Path) -> dict[int, dict[str, Any]]:
    """Records of ``DIR/episodes.jsonl`` by episode index (the last record of an index wins)."""
    path = Path(out_dir) / INDEX_FILE
    records: dict[int, dict[str, Any]] = {}
    if not path.exists():
        return records
    with path.open() as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line from a killed run: that episode is simply re-run
            if isinstance(rec, dict) and isinstance(rec.get("index"), int):
                records[rec["index"]] = rec
    return records


def load_episode(out_dir: str | Path, index: int) -> dict[str, np.ndarray]:
    """The arrays of ``DIR/episodes/{index:05d}.npz``."""
    with np.load(Path(out_dir) / EPISODE_DIR / f"{index:05d}.npz") as z:
        return {k: z[k] for k in z.files}


def summarize(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, mean/median steps (all and successful), errors, safety totals."""
    recs = list(records)
    n = len(recs)
    succ = [r for r in recs if r.get("success")]
    steps = [int(r.get("steps", 0)) for r in recs]
    s_steps = [int(r.get("steps", 0)) for r in succ]
    violations: Counter = Counter()
    holds = alarms = 0
    for r in recs:
        s = r.get("safety") or {}
        violations.update({k: int(v) for k, v in (s.get("violations") or {}).items()})
        holds += int(s.get("holds", 0) or 0)
        alarms += int(s.get("alarms", 0) or 0)
    return {
        "episodes": n,
        "successes": len(succ),
        "success_rate": (len(succ) / n) if n else None,
        "mean_steps": float(np.mean(steps)) if steps else None,
        "median_steps": float(np.median(steps)) if steps else None,
        "mean_steps_success": float(np.mean(s_steps)) if s_steps else None,
        "errors": sum(1 for r in recs if r.get("error")),
        "violations": dict(violations),
        "holds": holds,
        "alarms": alarms,
    }


def format_summary(summary: dict[str, Any]) -> str:
    """A few human-readable lines for the end of a run."""
    n = summary["episodes"]
    if not n:
        return "no episodes"
    lines = [f"success {summary['successes']}/{n} ({100.0 * summary['success_rate']:.1f} %)",
             f"steps: mean {summary['mean_steps']:.1f}, median {summary['median_steps']:.0f}"
             + (f", mean over successes {summary['mean_steps_success']:.1f}"
                if summary["mean_steps_success"] is not None else "")]
    if summary["errors"]:
        lines.append(f"errors: {summary['errors']} episode(s) ended by a connection/server error")
    if summary["violations"] or summary["holds"] or summary["alarms"]:
        v = ", ".join(f"{k} {c}" for k, c in sorted(summary["violations"].items())) or "none"
        lines.append(f"safety: violations {v}; holds {summary['holds']}; alarms {summary['alarms']}")
    return "\n".join(lines)


def select_episode(arrays: dict[str, np.ndarray], success: bool, *, actions: str = "raw_actions",
                   prefix: int | None = None) -> dict[str, Any] | None:
    """One episode of a `POST /v1/monitors/select` body from its npz arrays (None when it has no step).

    With ``chunk_start`` (T,) the steps go as chunk records: ``chunks`` = the executed steps of each
    chunk, without ``executed`` (a robot records no chunk's unexecuted tail), and the sample sets of sample
    dispersion (``samples``) when the episode recorded them; else as ``actions``.
    actions: "raw_actions" (what the policy asked for) or "executed_actions"; prefix: the first steps only.
    """
    acts = np.asarray(arrays[actions], dtype=np.float64)
    if prefix is not None:
        acts = acts[:prefix]
    if acts.ndim != 2 or acts.shape[0] == 0:
        return None
    starts = np.asarray(arrays.get("chunk_start", np.zeros(0, dtype=bool)), dtype=bool)[:acts.shape[0]]
    if starts.shape != (acts.shape[0],) or not starts[0]:
        return {"success": bool(success), "actions": acts.tolist()}
    cuts = np.flatnonzero(starts)[1:]
    body: dict[str, Any] = {"success": bool(success), "chunks": [c.tolist() for c in np.split(acts, cuts)]}
    sets = arrays.get("sample_actions")   # sample dispersion (clients/episode.py): (C, N, H, D), one per chunk
    if sets is not None and np.shape(sets)[0] == int(np.count_nonzero(np.asarray(arrays["chunk_start"]))):
        body["samples"] = [None if np.isnan(chunk[0]).all() else
                           [None if np.isnan(s).any() else s.tolist() for s in chunk]
                           for chunk in np.asarray(sets, dtype=np.float64)[:len(body["chunks"])]]
    return body


def chunk_bounds(arrays: dict[str, np.ndarray]) -> list[tuple[int, int]]:
    """[start, end) of each chunk's executed steps in a recorded episode (``chunk_start`` (T,) bool; the first
    step always starts one), empty chunks left out."""
    t_len = int(np.asarray(arrays["raw_actions"]).shape[0])
    starts = np.flatnonzero(np.asarray(arrays.get("chunk_start", np.zeros(0, dtype=bool)), dtype=bool)).tolist()
    if not starts or starts[0] != 0:
        starts = [0, *starts]
    return [(a, b) for a, b in zip(starts, [*starts[1:], t_len], strict=True) if b > a]


def policy_episode(arrays: dict[str, np.ndarray], success: bool, keys: list[str]) -> dict[str, Any] | None:
    """One recorded rollout as a chunk record of ``POST /v1/contracts/{name}/calibrate-policy``: the raw
    executed steps of each chunk and the observation values (``obs_<key>``, KEYS) the robot sent with its
    request. None when it has no step or a non-finite action (an episode the proxy held)."""
    from safecontract.clients.episode import OBSERVATION_PREFIX

    raw = np.asarray(arrays["raw_actions"], dtype=np.float64)
    if raw.ndim != 2 or raw.shape[0] == 0 or not np.isfinite(raw).all():
        return None
    bounds = chunk_bounds(arrays)
    obs = {k: np.asarray(arrays[OBSERVATION_PREFIX + k], dtype=np.float64) for k in keys}
    return {"success": bool(success), "chunks": [raw[a:b].tolist() for a, b in bounds],
            "observations": [{k: v[a].tolist() for k, v in obs.items()} for a, _ in bounds]}


def select_body_from_run(
    run_dir: str | Path,
    *,
    actions: str = "raw_actions",
    resamples: int = 2000,
    seed: int = 0,
    config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The `POST /v1/monitors/select` body for every finished episode of a run folder (``select_episode``).

    actions: which recorded stream the monitors see: "raw_actions" (what the policy asked for, as in
    the paper's monitor runs) or "executed_actions". Episodes that ended with an `error` are left out.
    """
    run_dir = Path(run_dir)
    if not (run_dir / INDEX_FILE).exists():
        raise ValueError(f"{run_dir}: not a run folder (no episodes.jsonl)")
    index = read_index(run_dir)
    episodes: list[dict[str, Any]] = []
    for i in sorted(index):
        rec = index[i]
        if rec.get("error"):
            continue
        episode = select_episode(load_episode(run_dir, i), bool(rec["success"]), actions=actions)
        if episode is not None:
            episodes.append(episode)
    if not episodes:
        raise ValueError(f"{run_dir}: no finished episodes to analyse")
    body: dict[str, Any] = {"episodes": episodes, "bootstrap": {"resamples": resamples, "seed": seed}}
    if config:
        body["config"] = config
    return body
