"""Reading run folders back: episode records and raw actions -> a monitor-selection request body.

A run folder (written by `sim_server.runner`) holds `episodes.jsonl` (one record per episode, the
last record of an index wins) and `episodes/NNNNN.npz` with `raw_actions` / `executed_actions`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from safecontract.clients.runner import load_episode, read_index


def select_body_from_run(
    run_dir: str | Path,
    *,
    actions: str = "raw_actions",
    resamples: int = 2000,
    seed: int = 0,
    config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The `POST /v1/monitors/select` body for every finished episode of a run folder.

    actions: which recorded stream the monitors see: "raw_actions" (what the policy asked for, as in
    the paper's monitor runs) or "executed_actions". Episodes that ended with an `error` are left out.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "episodes.jsonl").exists():
        raise ValueError(f"{run_dir}: not a run folder (no episodes.jsonl)")
    index = read_index(run_dir)
    episodes: list[dict[str, Any]] = []
    for i in sorted(index):
        rec = index[i]
        if rec.get("error"):
            continue
        arrays = load_episode(run_dir, i)
        acts = np.asarray(arrays[actions], dtype=np.float64)
        if acts.ndim != 2 or acts.shape[0] == 0:
            continue
        episodes.append({"success": bool(rec["success"]), "actions": acts.tolist()})
    if not episodes:
        raise ValueError(f"{run_dir}: no finished episodes to analyse")
    body: dict[str, Any] = {"episodes": episodes, "bootstrap": {"resamples": resamples, "seed": seed}}
    if config:
        body["config"] = config
    return body
