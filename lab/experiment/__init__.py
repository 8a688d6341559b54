"""`safecontract experiment`: the founding paper's study (algorithms.md §6), reproducibly, plus what it lacked.

For one task and several policies, under several enforcement conditions, over the SAME seeds:

1. record expert demonstrations in-process (cached in the experiment folder);
2. calibrate the contract through a proxy's REST endpoint (``POST /v1/contracts/NAME/calibrate``), with
   the robot's hard envelope and ``state_key`` (its robot profile: PushT [0, 512]² px, ALOHA the MJCF
   joint ranges; both "observation.state"), ``alpha`` (the monitored soft tier) and ``beta`` (the
   alarm's budget over episodes);
3. start a LocalStack (one policy server for the specs, one proxy per condition; condition ``none`` is
   the proxy in ``monitor`` mode: nothing enforced, violations and monitors still recorded) and run every
   (policy, condition) with the real openpi-client through its proxy (episode i: seed S+i). By default
   the task's expert alone runs first: the nominal row (``--no-nominal`` leaves it out);
4. analyse (`analyze_experiment`): success with Wilson CIs and Fisher p vs ``none``; the trust numbers
   (steps modified, false alarms on successes, detection on failures, lead time; ``alarms.py``); violations, holds,
   alarms, jerk RMS and stall steps; monitor AUROCs with bootstrap CIs, Holm p-values and the
   recommendation (``select_monitors`` on the ``none`` runs' raw actions, like the paper's monitor runs);
   beyond the paper: episode-length AUROC, fixed-prefix AUROCs (k = 25, 50, 100 steps), and the alarm
   lead times of the contract's detector by exact replay.

Folder ``DIR``::

    experiment.json          the configuration (checked on resume) and the policy -> folder map
    demos/demos.npz          expert demos (calibration format) + demos/summary.json
    contract.json            the calibrated contract as stored by the proxy; calibration.json its report
    stack/                   proxy.db (contracts, audit), logs/ of every service
    <policy>/<condition>/    a runner run folder (episodes.jsonl, episodes/NNNNN.npz, run.json)
    <policy>/shift-KIND=VALUE/  the same in a shifted world (``--shift``, through the ``none`` proxy)
    <policy>/calibration/    ``--detection``: rollouts in distribution on seeds S+2,000,000+i (through ``none``)
    results.json, table.md, fig_auroc.png, fig_auroc_heatmap.png (policy x monitor), fig_violations.png

Shifted worlds (``cfg.shifts``, PushT only, ``clients/shifts.py``): every policy, the task's expert included,
also runs the same seeds in each world; ``analysis.shift_results`` gives per world each policy's success
against its own in distribution (condition ``none``), the expert's success there (the world's difficulty),
and whether the world is benign for it (success not lowered).

Detection (``--detection``, ``detection.py``): per policy, every monitor's threshold from its own calibration
rollouts (a conformal quantile of their per-episode maxima at β), the fitted families cross-fitted on them,
then TPR / FPR, balanced accuracy, lead and AUROC at fixed steps on the ``none`` runs and each shifted world
(``results.json`` ``policies[NAME].detection``, a table.md section).

Modules: ``config`` (what to run, the folder's config file), ``calibration`` (demos, contract),
``runs`` (stacks and runner calls), ``analysis``, ``alarms`` and ``detection`` (numbers from the run folders);
``lab/report.py`` renders them.

Resume: rerunning the same command resumes every run folder (the runner skips finished episodes); the
demos and the contract are reused. A different configuration in an existing folder is an error.

Two kinds of alarm numbers. The trust numbers (``alarms.trust_summary``) come from the episode
records: what the proxy counted and when the robot was told. The replay (documented choice): the
recorded raw actions of each episode are replayed, chunk by chunk as the robot executed them (the
runner's ``chunk_start``), through a ``SafetyGuard`` built from the stored contract in monitor mode.
The detector sees only the raw executed steps, exactly as in the proxy, so the replay is
deterministic and exact; the replayed alarm count is checked against the proxy's alarm count of the
episode (``replay_alarm_mismatches``). Only the last chunk may legitimately differ by one alarm (the
proxy scores its unexecuted tail; a robot's own tally misses an alarm raised on the last chunk):
those are counted apart (``alarm_count_differs_on_last_chunk``). The alarm time is the first step of
the chunk whose observation raised it: the detector's own knowledge time, independent of when the
relay tells the robot (one chunk later).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from safecontract.lab.experiment.alarms import replay_alarms, trust_summary
from safecontract.lab.experiment.analysis import analyze_experiment, condition_summary, monitor_config_for
from safecontract.lab.experiment.calibration import calibrate_via_proxy, ensure_demos, envelope_for
from safecontract.lab.experiment.config import (
    CONDITIONS,
    CONFIG_FILE,
    IDENTITY_KEYS,
    RESULTS_FILE,
    TABLE_FILE,
    ExperimentConfig,
    ExperimentError,
    policy_label,
    policy_slugs,
    prepare_folder,
    write_json,
)
from safecontract.lab.experiment.runs import run_all

log = logging.getLogger(__name__)


def run_experiment(cfg: ExperimentConfig) -> dict[str, Any]:
    """Run (or resume) the experiment and write results.json, table.md and the figures. Returns results.

    With ``cfg.nominal`` the task's expert alone is added as the first policy (``with_nominal``).
    """
    import secrets

    from safecontract.lab.demos import min_alarm_episodes

    cfg = cfg.with_nominal()
    cfg.validate()
    if cfg.demos < min_alarm_episodes(cfg.beta):
        log.warning("--demos %d: fewer than the %d held-out episodes the alarm guarantee at beta=%g needs",
                    cfg.demos, min_alarm_episodes(cfg.beta), cfg.beta)
    t0 = time.perf_counter()
    out = Path(cfg.out).resolve()  # the stacks run their processes in folders of their own: one db path for all
    folders = prepare_folder(cfg, out)
    (out / "stack").mkdir(exist_ok=True)
    db = out / "stack" / "proxy.db"
    token = secrets.token_urlsafe(24)
    ray_started = False
    if cfg.ray:
        from safecontract.lab.ray_backend import connect

        ray_started = connect(cfg.ray, num_cpus=cfg.workers)  # --workers bounds a local Ray instance too
    try:
        t_demo = time.perf_counter()
        demos = ensure_demos(cfg, out)
        contract = calibrate_via_proxy(cfg, out, demos, db, token)
        t_demo = time.perf_counter() - t_demo
        walls = run_all(cfg, out, folders, db, token)
    finally:
        if ray_started:
            import ray

            ray.shutdown()
    results = analyze_experiment(out, cfg, folders, contract, demos)
    results["timings"] = {"demos_and_calibration_s": round(t_demo, 3), "runs_s": walls,
                          "total_s": round(time.perf_counter() - t0, 3)}
    write_outputs(out, results)
    return results


def write_outputs(out: Path, results: dict[str, Any]) -> None:
    """results.json, table.md and the figures under ``out``."""
    from safecontract.lab.report import render_table, write_figures

    write_json(out / RESULTS_FILE, results)
    (out / TABLE_FILE).write_text(render_table(results))
    write_figures(results, out)


def analyze_folder(out: str | Path) -> dict[str, Any]:
    """Re-analyse an existing experiment folder (no runs) and rewrite its outputs; returns the results."""
    from safecontract.lab.demos import load_demos

    out = Path(out)
    meta = json.loads((out / CONFIG_FILE).read_text())
    ident = meta["config"]
    # The folder's policies already include the nominal row, if it ran: never add it again.
    cfg = ExperimentConfig(out=str(out), nominal=False, **{k: ident[k] for k in IDENTITY_KEYS if k in ident})
    contract = json.loads((out / "contract.json").read_text())
    results = analyze_experiment(out, cfg, meta["folders"], contract, load_demos(out / "demos" / "demos.npz"))
    prev = out / RESULTS_FILE
    if prev.exists():  # keep the timings of the run that produced the episodes
        try:
            timings = json.loads(prev.read_text()).get("timings")
        except json.JSONDecodeError:
            timings = None
        if timings is not None:
            results["timings"] = timings
    write_outputs(out, results)
    return results


__all__ = ["CONDITIONS", "ExperimentConfig", "ExperimentError", "analyze_experiment", "analyze_folder",
           "calibrate_via_proxy", "condition_summary", "ensure_demos", "envelope_for", "monitor_config_for",
           "policy_label", "policy_slugs", "replay_alarms", "run_experiment", "trust_summary"]
