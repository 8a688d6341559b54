"""Probe: do the chunk-consistency, observation-novelty and dynamics-consistency families predict failure?

    python -m safecontract.bench.failure_probe --reference 40 --calibration 30 --test 20 --workers 2 \\
        --cache /tmp/failure_probe/rollouts.pkl

In-process (no network, no proxy) rollouts of a LeRobot checkpoint (``--checkpoint``; default the shipped Diffusion
``data/checkpoints/pusht/diffusion_s4-010000``, ``make_policy(path)``), executing K steps per chunk as it is served
(its ``n_action_steps``, 4 for the Diffusion; a VQ-BeT's ``action_chunk_size``). Per chunk the
probe records the raw chunk, the executed count and the observation at the chunk's request
(``observation.state``, ``observation.environment_state``), and builds the ChunkViews the guard would build.

Raw chunk: the Diffusion's served chunk is ``n_action_steps`` = 4 = K long, so it has no unexecuted tail and chunk
consistency has nothing to compare. The probe asks the same model for its whole predicted horizon instead
(``n_action_steps`` set to horizon − n_obs_steps + 1 = 15: the steps from the current one on); the sampling
noise is drawn for the whole horizon either way, so the executed 4 steps are exactly the shipped serving's.

Seed layout (fixed, as in ``shared/design/failure_prediction.md``'s shift probe):
reference (families fitted on them)   in distribution, seeds 40000 + i, i < --reference
calibration (thresholds)              in distribution, seeds 40060 + i, i < --calibration
test                                  in distribution and every --shift world, the SAME seeds 40090 + i, i < --test
Reference seeds are never test seeds (a shifted episode would look like its reference twin at first).

Thresholds: ``proxy/alarm/policy_calibration.py`` (conformal quantile of per-episode maxima, β = --beta,
``fallback="all"``: the policy succeeds too rarely for 20 calibration successes); scoring:
``proxy/selection/detection.py`` (TPR / FPR with Wilson intervals, balanced accuracy, lead, AUROC among
still-running episodes). ``--cache``: every rollout is kept there by (world, seed) and read back by a later
run of the same checkpoint, which records only the episodes it lacks (refit, rescore or add test seeds without
re-running the policy).
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_CHECKPOINT = "data/checkpoints/pusht/diffusion_s4-010000"
DEFAULT_SHIFTS = ("block_scale=1.4", "damping=0.5")
OBS_KEYS = ("observation.state", "observation.environment_state")
#: First seed of each role (fixed layout, module docstring).
SEED_REFERENCE, SEED_CALIBRATION, SEED_TEST = 40000, 40060, 40090
FAMILIES = ("chunk_consistency", "observation_novelty", "dynamics_consistency")

_CACHE: dict[str, Any] = {}


def _policy(checkpoint: str) -> Any:
    """The checkpoint as served (one torch thread); a Diffusion is asked for its whole horizon (module
    docstring), any other architecture serves its own chunk (``n_action_steps`` / ``action_chunk_size``)."""
    if "policy" not in _CACHE:
        import torch

        torch.set_num_threads(1)  # two workers on two cores: more threads only contend
        from safecontract.sim_server.policies import make_policy

        policy = make_policy(checkpoint)
        cfg = policy.policy.config
        _CACHE["k"] = int(policy.horizon)  # K executed per chunk, as served
        inner = getattr(policy.policy, "diffusion", None)
        if inner is not None:
            full = int(cfg.horizon) - int(cfg.n_obs_steps) + 1
            cfg.n_action_steps = full
            inner.config.n_action_steps = full   # (the same object in LeRobot 0.6; set both)
            policy.horizon = full
        _CACHE["policy"] = policy
    return _CACHE["policy"]


def _episode(job: tuple[str, str | None, int]) -> dict[str, Any]:
    """One seeded episode in one world: per chunk (raw (H, 2) float64, executed count, observation, step)."""
    checkpoint, shift, seed = job
    from safecontract.clients.tasks import make_task

    policy = _policy(checkpoint)
    k = _CACHE["k"]
    key = f"task:{shift or ''}"
    if key not in _CACHE:
        _CACHE[key] = make_task("pusht", obs_keys=list(OBS_KEYS), shift=shift)
    task = _CACHE[key]
    t0 = time.perf_counter()
    policy.reset(seed)
    obs = dict(task.reset(seed))
    obs["reset"], obs["seed"] = True, int(seed)
    chunks: list[dict[str, Any]] = []
    steps, done, info = 0, False, {}
    while not done and steps < task.max_steps:
        observation = {name: np.array(obs[name], dtype=np.float64) for name in OBS_KEYS}
        raw = np.asarray(policy.infer(obs), dtype=np.float64)
        start, n = steps, 0
        for a in raw[:k]:
            obs, done, info = task.step(a)
            steps += 1
            n += 1
            if done or steps >= task.max_steps:
                break
        chunks.append({"raw": raw, "executed": n, "observation": observation, "step_start": start})
    return {"world": shift, "seed": int(seed), "success": bool(info.get("success", False)), "steps": steps,
            "max_coverage": float(info.get("max_coverage", 0.0)), "wall_s": time.perf_counter() - t0,
            "chunks": chunks}


def record_rollouts(checkpoint: str, jobs: Sequence[tuple[str | None, int]], workers: int) -> list[dict[str, Any]]:
    """Run every (world, seed) job in ``workers`` spawned processes; records in job order."""
    full = [(checkpoint, w, s) for w, s in jobs]
    if workers == 1:
        return [_episode(j) for j in full]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(_episode, full, chunksize=4))


def chunk_views(record: Mapping[str, Any]) -> list[Any]:
    """The guard's ChunkViews of one recorded episode (previous chunk and observation filled in)."""
    from safecontract.proxy.monitors.base import ChunkView

    views, prev = [], None
    for i, c in enumerate(record["chunks"]):
        raw = np.asarray(c["raw"], dtype=np.float64)
        n = int(c["executed"])
        views.append(ChunkView(raw[:n], raw, None if prev is None else prev[0], 0 if prev is None else prev[1],
                               c["observation"]["observation.state"], int(c["step_start"]), i, None,
                               c["observation"]))
        prev = (raw, n)
    return views


def traces(records: Sequence[Mapping[str, Any]], params: Mapping[str, Any], families: Sequence[str]) -> list[Any]:
    """EpisodeTraces of the families' metrics, streamed chunk by chunk through a MonitorSet with ``params``
    (``monitor_traces`` takes no params and drops the observation, so the probe streams them itself)."""
    from safecontract.proxy.alarm.policy_calibration import EpisodeTrace
    from safecontract.proxy.monitors.base import MonitorSet
    from safecontract.proxy.monitors.config import MonitorConfig

    out = []
    for r in records:
        ms = MonitorSet(MonitorConfig.for_task("pusht"), 2, backend="numpy", families=families, params=params)
        views = chunk_views(r)
        rows = [dict(ms.update(v)) for v in views]
        names = list(rows[0]) if rows else []
        out.append(EpisodeTrace(r["success"], int(r["steps"]), np.array([v.step_start for v in views], dtype=np.int64),
                                {n: np.array([row[n] for row in rows]) for n in names}))
    return out


def _merge(a: Any, b: Any, suffix: str = "") -> Any:
    """One EpisodeTrace with the values of two traces of the same episode (b's names + ``suffix``)."""
    from safecontract.proxy.alarm.policy_calibration import EpisodeTrace

    return EpisodeTrace(a.success, a.length, a.steps, {**a.values, **{k + suffix: v for k, v in b.values.items()}})


def _load_or_record(a: argparse.Namespace, jobs: list[tuple[str | None, int]]) -> list[dict[str, Any]]:
    """The records of ``jobs``: those in the cache (same checkpoint) are read, the rest recorded and added."""
    checkpoint = os.path.abspath(a.checkpoint)
    have: dict[tuple[str | None, int], dict[str, Any]] = {}
    if a.cache and Path(a.cache).exists():
        with open(a.cache, "rb") as f:
            blob = pickle.load(f)  # noqa: S301 (this script's own cache file, never a download)
        if "records" in blob:      # the first format: one list in the order of its jobs
            blob = {"checkpoint": blob["key"]["checkpoint"],
                    "episodes": dict(zip(map(tuple, blob["key"]["jobs"]), blob["records"], strict=True))}
        if blob["checkpoint"] == checkpoint:
            have = blob["episodes"]
    todo = [j for j in jobs if j not in have]
    print(f"({len(jobs) - len(todo)} episodes read from the cache, {len(todo)} to record)")
    if todo:
        t0 = time.perf_counter()
        have.update(zip(todo, record_rollouts(a.checkpoint, todo, a.workers), strict=True))
        print(f"(recorded {len(todo)} episodes in {time.perf_counter() - t0:.0f} s on {a.workers} worker(s))")
        if a.cache:
            Path(a.cache).parent.mkdir(parents=True, exist_ok=True)
            with open(a.cache, "wb") as f:
                pickle.dump({"checkpoint": checkpoint, "episodes": have}, f)
    return [have[j] for j in jobs]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.bench.failure_probe", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT,
                   help=f"LeRobot checkpoint folder ({DEFAULT_CHECKPOINT}; a VQ-BeT works too)")
    p.add_argument("--reference", type=int, default=40, help="reference episodes the families are fitted on (40)")
    p.add_argument("--calibration", type=int, default=30, help="calibration episodes for the thresholds (30)")
    p.add_argument("--test", type=int, default=20, help="test episodes per world, the same seeds in each (20)")
    p.add_argument("--shift", action="append", default=None, metavar="KIND=VALUE",
                   help=f"a shifted test world, repeatable (default: {' '.join(DEFAULT_SHIFTS)})")
    p.add_argument("--beta", type=float, default=0.1, help="target false-alarm rate (0.1)")
    p.add_argument("--workers", type=int, default=2, help="processes (2)")
    p.add_argument("--cache", default=None, help="pickle of the rollouts: written, and reused when it matches")
    p.add_argument("--json", default=None, help="also write the detection dict and the fitted params' sizes here")
    p.add_argument("--record-only", action="store_true", help="record (and cache) the rollouts, score nothing")
    a = p.parse_args(argv)
    if min(a.reference, a.calibration, a.test, a.workers) < 1:
        p.error("--reference, --calibration, --test and --workers must be >= 1")
    if a.reference > SEED_CALIBRATION - SEED_REFERENCE or a.calibration > SEED_TEST - SEED_CALIBRATION:
        p.error("the fixed seed layout holds at most 60 reference and 30 calibration episodes")
    from safecontract.clients.shifts import parse_shifts

    try:
        shifts = [str(s) for s in parse_shifts(a.shift or DEFAULT_SHIFTS)]
    except ValueError as exc:
        p.error(str(exc))
    jobs: list[tuple[str | None, int]] = (
        [(None, SEED_REFERENCE + i) for i in range(a.reference)]
        + [(None, SEED_CALIBRATION + i) for i in range(a.calibration)]
        + [(w, SEED_TEST + i) for w in (None, *shifts) for i in range(a.test)])
    recs = _load_or_record(a, jobs)
    if a.record_only:
        return 0
    return _score(a, recs, shifts)


def _score(a: argparse.Namespace, recs: list[dict[str, Any]], shifts: list[str]) -> int:
    import json

    from safecontract.proxy.monitors.base import families
    from safecontract.proxy.monitors.config import MonitorConfig
    from safecontract.proxy.selection.detection import detection_markdown, score_detection

    ref = recs[:a.reference]
    cal = recs[a.reference:a.reference + a.calibration]
    rest = recs[a.reference + a.calibration:]
    worlds: dict[str | None, list[dict[str, Any]]] = {None: rest[:a.test]}
    for i, w in enumerate(shifts):
        worlds[w] = rest[(i + 1) * a.test:(i + 2) * a.test]
    config = MonitorConfig.for_task("pusht")
    ref_views = [chunk_views(r) for r in ref]
    params: dict[str, Any] = {}
    fit_s: dict[str, float] = {}
    for cls in families(FAMILIES):
        t0 = time.perf_counter()
        fitted = cls.fit(ref_views, config, observation_keys=OBS_KEYS, seed=0)
        fit_s[cls.name] = time.perf_counter() - t0
        if fitted is not None:
            params[cls.name] = json.loads(json.dumps(fitted))   # as a contract stores them
    # the dynamics model on absolute actions too (the views without the robot's state), for comparison
    absolute = json.loads(json.dumps(families(["dynamics_consistency"])[0].fit(
        [[v._replace(state=None) for v in ep] for ep in ref_views], config, observation_keys=OBS_KEYS, seed=0)))
    worlds_t: dict[str | None, list[Any]] = {}
    per_chunk: dict[str, float] = {}
    for label, rs in (("calibration", cal), *((w, worlds[w]) for w in worlds)):
        key = label if label != "calibration" else "_cal"
        merged = None
        for fam in FAMILIES:
            t0 = time.perf_counter()
            part = traces(rs, params, (fam,))
            per_chunk[fam] = per_chunk.get(fam, 0.0) + time.perf_counter() - t0
            merged = part if merged is None else [_merge(x, y) for x, y in zip(merged, part, strict=True)]
        alt = traces(rs, {"dynamics_consistency": absolute}, ("dynamics_consistency",))
        worlds_t[key] = [_merge(x, y, suffix="@absolute") for x, y in zip(merged, alt, strict=True)]
    n_chunks = sum(len(r["chunks"]) for r in recs[a.reference:])
    cal_t, test_t = worlds_t.pop("_cal"), worlds_t.pop(None)
    shift_t = {w: worlds_t[w] for w in shifts}
    sizes = {k: len(json.dumps(v)) for k, v in params.items()}
    k = max(int(c["executed"]) for c in recs[0]["chunks"])
    print(f"{Path(a.checkpoint).name}: K = {k} executed per chunk, raw chunk of {len(recs[0]['chunks'][0]['raw'])} "
          f"steps. Fit on {len(ref)} reference episodes: " + ", ".join(f"{k} {v:.2f} s" for k, v in fit_s.items())
          + "; params JSON " + ", ".join(f"{k} {v / 1e3:.0f} kB" for k, v in sizes.items()) + ". Per chunk "
          "(numpy, streamed through a MonitorSet, this machine): "
          + ", ".join(f"{k} {1e6 * v / max(1, n_chunks):.0f} us" for k, v in per_chunk.items()))
    print("")
    print("| world | seeds | success | mean steps | mean max coverage |")
    print("| --- | --- | --- | --- | --- |")
    for label, rs, s0 in (("reference", ref, SEED_REFERENCE), ("calibration", cal, SEED_CALIBRATION),
                          *((("in distribution (test)" if w is None else f"`{w}`"), worlds[w], SEED_TEST)
                            for w in worlds)):
        k = sum(r["success"] for r in rs)
        print(f"| {label} | {s0}–{s0 + len(rs) - 1} | {k}/{len(rs)} | {np.mean([r['steps'] for r in rs]):.0f} | "
              f"{np.mean([r['max_coverage'] for r in rs]):.2f} |")
    print("")
    det = score_detection(cal_t, test_t, shift_t, beta=a.beta, pairs=(), fallback="all")
    print(detection_markdown(det, policy=Path(a.checkpoint).name))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"detection": det, "params_bytes": sizes, "fit_s": fit_s}, indent=1))
    wall = [r["wall_s"] for r in recs]
    print(f"per-episode wall {np.median(wall):.1f} s median (max {max(wall):.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
