"""The experiment's detection study (``--detection``): do the monitors warn before a policy fails, scored as the
detection literature scores (``proxy/selection/detection.py``), with thresholds from the policy's own rollouts.

Rollouts, per policy (run folders, ``runs.py``): *calibration* in distribution on seeds of their own
(``<policy>/calibration``, seeds S + ``CALIBRATION_SEED_OFFSET`` + i), *test* in distribution (the ``none``
condition, seeds S + i) and in every shifted world on the same seeds S + i. Every rollout went through the
``none`` proxy (monitor mode: nothing enforced, so the policy's own failures are measured).

What a monitor sees is what the proxy sees, rebuilt from each episode's record (``clients/runner.py``): its
chunks (``chunk_start``), the raw executed actions (``raw_actions``; the recorded chunks carry no unexecuted
tail, so ``chunk_consistency`` has nothing to compare unless a policy's chunks overlap), and the observation
values the robot sent at each chunk's request (``obs_<key>``: the LeRobot keys ``observation.*``, state
vectors only; privileged simulator keys such as ``sim_state`` are left out), the contract's ``state_key`` as
the robot's state, and with ``--samples N`` each chunk's sample set (``sample_actions``, whole chunks: the
``sample_dispersion`` family computes offline exactly what the proxy computed).

Fitted families (``observation_novelty``, ``dynamics_consistency``) are fitted on the calibration rollouts
themselves, **cross-fitted**: the calibration episodes are split into ``FOLDS`` folds by index, each fold's
traces come from params fitted on the other folds, and the thresholds (conformal quantile over per-episode
maxima, ``alarm/policy_calibration.py``) rest on those out-of-fold traces; the test traces use params fitted on
every calibration episode. A model fitted on more episodes is at least as close to a new one, so out-of-fold
scores are, if anything, higher than a test episode's: the thresholds err on the quiet side.

``detection_results`` returns ``results.json``'s ``policies[NAME].detection`` (``score_detection``'s dict, plus
the seeds and the fit); pure: reads run folders, no services.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.lab.experiment.config import CALIBRATION_CELL, SHIFT_CONDITION, ExperimentConfig

#: Folds of the cross-fitting (module docstring; ``policy_alarm.cross_fitted_traces``).
FOLDS = 5
#: Observation keys the fitted families read: those the robot sends under LeRobot's names (``observation.*``).
OBSERVATION_KEY_PREFIX = "observation."
#: The families' headline metrics, combined in pairs (both / either) in the tables.
PAIR_METRICS = ("observation_novelty", "dynamics_residual", "chunk_consistency_max", "observation_stagnation")


def observation_keys(arrays: Sequence[Mapping[str, np.ndarray]]) -> list[str]:
    """The ``observation.*`` keys recorded (``obs_<key>``) in every one of these episodes, sorted."""
    from safecontract.clients.episode import OBSERVATION_PREFIX

    common: set[str] | None = None
    for arrs in arrays:
        keys = {k[len(OBSERVATION_PREFIX):] for k in arrs if k.startswith(OBSERVATION_PREFIX + OBSERVATION_KEY_PREFIX)}
        common = keys if common is None else common & keys
    return sorted(common or ())


def episode_views(arrays: Mapping[str, np.ndarray], keys: Sequence[str], state_key: str | None) -> list[Any]:
    """The ChunkViews the proxy built for one recorded episode (module docstring), in order."""
    from safecontract.clients.episode import OBSERVATION_PREFIX, SAMPLE_ACTIONS
    from safecontract.clients.runfolder import chunk_bounds
    from safecontract.proxy.monitors.base import ChunkView

    raw = np.asarray(arrays["raw_actions"], dtype=np.float64)
    obs = {k: np.asarray(arrays[OBSERVATION_PREFIX + k], dtype=np.float64) for k in keys
           if OBSERVATION_PREFIX + k in arrays}
    state_arr = np.asarray(arrays[OBSERVATION_PREFIX + state_key], dtype=np.float64) \
        if state_key and OBSERVATION_PREFIX + state_key in arrays else None
    # sample dispersion's per-chunk sample sets (C, N, H, D), one row per chunk start (clients/episode.py)
    bounds = chunk_bounds(arrays)
    sample_sets = np.asarray(arrays[SAMPLE_ACTIONS], dtype=np.float64) if SAMPLE_ACTIONS in arrays else None
    if sample_sets is not None and sample_sets.shape[0] != len(bounds):
        sample_sets = None
    views: list[Any] = []
    prev: tuple[np.ndarray, int] | None = None
    for i, (a, b) in enumerate(bounds):
        chunk = raw[a:b]
        samples = None if sample_sets is None or np.isnan(sample_sets[i, 0]).all() else sample_sets[i]
        views.append(ChunkView(chunk, chunk, None if prev is None else prev[0], 0 if prev is None else prev[1],
                               None if state_arr is None else state_arr[a], a, i, None,
                               {k: v[a] for k, v in obs.items()} if obs else None, samples))
        prev = (chunk, b - a)
    return views


def _usable(eps: Sequence[tuple[dict[str, Any], dict[str, np.ndarray]]]) -> list[tuple[dict, dict]]:
    return [(r, a) for r, a in eps if np.asarray(a["raw_actions"]).shape[0] > 0
            and np.isfinite(np.asarray(a["raw_actions"])).all()]


def detection_results(out: Path, cfg: ExperimentConfig, spec: str, folder: str, contract: Mapping[str, Any],
                      config: Any, expert_success: Mapping[str, float | None]) -> dict[str, Any]:
    """``policies[spec].detection`` (module docstring). config: the monitors' thresholds (MonitorConfig)."""
    from safecontract.lab.experiment.analysis import finished

    cal_eps = finished(out / folder / CALIBRATION_CELL, cfg.n_calibration)
    test_eps = finished(out / folder / SHIFT_CONDITION, cfg.episodes)
    worlds = {str(w): finished(out / folder / w.slug, cfg.episodes) for w in cfg.shift_worlds()}
    seeds = {"calibration": [cfg.calibration_seed, cfg.calibration_seed + cfg.n_calibration - 1],
             "test": [cfg.seed, cfg.seed + cfg.episodes - 1]}
    return score_rollouts(cal_eps, test_eps, worlds, contract, config, beta=cfg.beta, seed=cfg.seed,
                          expert_success=expert_success, seeds=seeds)


def score_rollouts(cal_eps: Sequence[tuple[dict[str, Any], dict[str, np.ndarray]]],
                   test_eps: Sequence[tuple[dict[str, Any], dict[str, np.ndarray]]],
                   worlds: Mapping[str, Sequence[tuple[dict[str, Any], dict[str, np.ndarray]]]],
                   contract: Mapping[str, Any], config: Any, *, beta: float, seed: int = 0,
                   expert_success: Mapping[str, float | None] | None = None,
                   seeds: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The detection scoring of recorded rollouts ((record, arrays) pairs, ``analysis.finished``): calibration
    (in distribution, seeds of their own), in-distribution test, and test per shifted world (its canonical text);
    the families cross-fitted on the calibration rollouts (module docstring). Returns ``score_detection``'s dict
    plus ``seeds`` and ``fit``, or ``{"error": why}`` when the calibration rollouts are too few."""
    from safecontract.proxy.alarm.policy_alarm import cross_fitted_traces, fit_families
    from safecontract.proxy.alarm.policy_calibration import monitor_traces
    from safecontract.proxy.monitors.action_stream import BASELINE_METRICS
    from safecontract.proxy.monitors.sample_dispersion import SampleDispersion
    from safecontract.proxy.selection.detection import score_detection

    cal_eps, test_eps = _usable(cal_eps), _usable(test_eps)
    worlds = {w: _usable(eps) for w, eps in worlds.items()}
    seeds = dict(seeds or {})
    if len(cal_eps) < FOLDS:
        return {"error": f"{len(cal_eps)} usable calibration rollouts: the cross-fitting needs at least {FOLDS}",
                "seeds": seeds}
    state_key = contract.get("state_key")
    keys = observation_keys([a for _, a in cal_eps + test_eps + [e for w in worlds.values() for e in w]])
    dim = int(np.asarray(cal_eps[0][1]["raw_actions"]).shape[1])
    cal_views = [episode_views(a, keys, state_key) for _, a in cal_eps]
    cal_traces = cross_fitted_traces(cal_views, [bool(r["success"]) for r, _ in cal_eps],
                                     [int(r["steps"]) for r, _ in cal_eps], config, dim, keys, folds=FOLDS,
                                     seed=seed)
    params = fit_families(cal_views, config, keys, seed=seed)

    def traces(eps: list[tuple[dict, dict]]) -> list[Any]:
        return [monitor_traces(episode_views(a, keys, state_key), config, dim, success=bool(r["success"]),
                               length=int(r["steps"]), params=params) for r, a in eps]

    test_traces = traces(test_eps)
    shift_traces = {w: traces(eps) for w, eps in worlds.items()}
    # episode_length is the length baseline, not a monitor: as a threshold on the steps so far it alarms on any
    # episode that outlasts the calibration ones, a few steps before a time-out (the length-only alarm is the
    # baseline the scoring reports instead).
    # Sample dispersion scores only rollouts that recorded samples (--samples N); without, it would be a row of zeros.
    sampled = any(v.samples is not None for views in cal_views for v in views)
    names = [m for m in cal_traces[0].values if m not in BASELINE_METRICS
             and (sampled or m not in SampleDispersion.metrics)]
    pairs = [(a, b) for i, a in enumerate(PAIR_METRICS) for b in PAIR_METRICS[i + 1:] if a in names and b in names]
    det = score_detection(cal_traces, test_traces, shift_traces, beta=beta, expert_success=expert_success or {},
                          monitors=names, pairs=pairs, fallback="all")
    det["seeds"] = seeds
    det["fit"] = {"observation_keys": keys, "state_key": state_key, "folds": FOLDS,
                  "families": {k: {kk: v[kk] for kk in ("n_rows", "n_transitions", "steps", "relative") if kk in v}
                               for k, v in params.items()}}
    return det


__all__ = ["FOLDS", "PAIR_METRICS", "detection_results", "episode_views", "observation_keys", "score_rollouts"]
