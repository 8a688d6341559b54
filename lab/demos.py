"""Demonstrations: in-process expert rollouts and the demo file format calibration reads.

Demo files (what ``safecontract calibrate DEMOS`` accepts):

* ``.npz``: one array per episode, named ``episode_0000``, ``episode_0001``, ...; each (T_i, D)
  float64 actions in env units (PushT: absolute agent targets, px);
* ``.json``: ``{"episodes": [{"actions": [[...], ...], ...}, ...]}`` (extra keys per episode, e.g.
  seed/success/steps, are allowed and ignored by calibration);
* a LeRobotDataset folder (``record_demos(..., out_format="lerobot")``, lab/lerobot_dataset.py): the
  actions plus the observation before each step (``observation.state``, ``observation.environment_state``
  where the task has one, camera frames with ``cameras=True``), what LeRobot policies train on.

``rollout_local`` runs a ChunkPolicy in-process, executing K steps of each (H, D) chunk the way
openpi's ActionChunkBroker does, with the same observation contract as the network runner (the
first observation carries ``"reset": True, "seed": seed``). No server is involved: this is the
fast path for recording expert demos and for benchmarks.

``calibration_payload`` is the body of ``POST /v1/contracts/{name}/calibrate`` that the demo and the
experiment send: the demos (arrays, or any demo file / LeRobotDataset folder), alpha/beta, the task's
hard envelope and ``state_key`` (robot profile).
``DEFAULT_DEMOS`` is how many demonstrations both record by default (why: its comment).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.clients.tasks import SimTask, camera_frame

#: Demonstrations recorded by default (`safecontract demo` and `safecontract experiment`). The alarm
#: threshold is a conformal quantile over held-out demo EPISODES: P(a new nominal episode alarms) <= beta
#: needs n >= 1/beta - 1 = 19 of them at beta = 0.05, and at exactly 19-20 the threshold is the largest
#: maximum, whose realised false-alarm rate (Beta(1, n) distributed over calibration sets) exceeds 0.10
#: with probability ~12 %. With 50 the threshold is the 49th of 50 maxima: expected rate 0.039,
#: P(rate > 0.10) ~3 %, 90th percentile 0.076. Cost, measured on the shared 2-core machine under load:
#: 10 PushT demos in 14 s on one worker, 50 in about 65 s with the demo's 2 workers; once, then cached.
DEFAULT_DEMOS = 50


def min_alarm_episodes(beta: float) -> int:
    """Held-out episodes the episode-level alarm guarantee needs at budget ``beta``: ceil(1/beta - 1)."""
    import math

    return max(1, math.ceil(1.0 / beta - 1.0 - 1e-9))


@dataclass
class LocalEpisode:
    """One in-process rollout. ``actions``: (T, D) executed actions in env units."""

    seed: int
    success: bool
    steps: int
    actions: np.ndarray
    coverage: float | None = None  # final (PushT)
    max_coverage: float | None = None
    wall_s: float = 0.0
    infer_ms: list[float] = field(default_factory=list)  # wall time of each policy.infer call
    # (T, ...) observation seen before each executed action, by wire key (only the keys asked for).
    observations: dict[str, np.ndarray] = field(default_factory=dict)

    def record(self) -> dict[str, Any]:
        """JSON-safe summary (no actions)."""
        return {"seed": self.seed, "success": self.success, "steps": self.steps, "coverage": self.coverage,
                "max_coverage": self.max_coverage, "wall_s": round(self.wall_s, 4)}


def rollout_local(task: SimTask, policy: Any, seed: int, *, exec_steps: int | None = None,
                  observation_keys: Sequence[str] = (), cameras: bool = False) -> LocalEpisode:
    """Run one seeded episode of ``policy`` (a ChunkPolicy) on ``task`` in-process.

    ``exec_steps`` K (default: the policy's metadata action_horizon) leading steps of each chunk
    are executed before the policy is asked again. ``observation_keys``: wire keys to record, each
    step, from the observation seen before the action (those the task's observations carry);
    ``cameras``: also render the task's camera (``camera_frame``) before every step (slow for ALOHA).
    """
    k = int(exec_steps if exec_steps is not None else policy.metadata["action_horizon"])
    if k < 1:
        raise ValueError(f"exec_steps must be >= 1, got {k}")
    t0 = time.perf_counter()
    policy.reset(seed)
    obs = dict(task.reset(seed))
    obs["reset"] = True
    obs["seed"] = int(seed)
    actions: list[np.ndarray] = []
    infer_ms: list[float] = []
    keys = [name for name in observation_keys if name in obs]
    recorded: dict[str, list[np.ndarray]] = {name: [] for name in keys}
    info: dict[str, Any] = {}
    done = False
    while not done and len(actions) < task.max_steps:
        ti = time.perf_counter()
        chunk = np.asarray(policy.infer(obs), dtype=np.float64)
        infer_ms.append((time.perf_counter() - ti) * 1e3)
        if chunk.ndim != 2 or chunk.shape[1] != task.action_dim or chunk.shape[0] < 1:
            raise ValueError(f"policy returned a chunk of shape {chunk.shape}, expected (H, {task.action_dim})")
        for a in chunk[:k]:
            for key in keys:
                recorded[key].append(np.array(obs[key], copy=True))
            if cameras:
                frame = camera_frame(task)
                if frame is None:
                    raise ValueError(f"task {getattr(task, 'name', task)!r} has no camera to record")
                recorded.setdefault(frame[0], []).append(frame[1])
            obs, done, info = task.step(a)
            actions.append(a)
            if done or len(actions) >= task.max_steps:
                break
    cov = info.get("coverage")
    mcov = info.get("max_coverage", cov)
    return LocalEpisode(seed=int(seed), success=bool(info.get("success", False)), steps=len(actions),
                        actions=np.asarray(actions, dtype=np.float64).reshape(-1, task.action_dim),
                        coverage=None if cov is None else float(cov),
                        max_coverage=None if mcov is None else float(mcov),
                        wall_s=time.perf_counter() - t0, infer_ms=infer_ms,
                        observations={key: np.stack(steps) for key, steps in recorded.items() if steps})


def save_demos(path: str | Path, episodes: Sequence[np.ndarray], meta: Sequence[dict[str, Any]] | None = None) -> Path:
    """Write (T_i, D) episodes as ``.npz`` (``episode_0000``, ...) or ``.json`` (by suffix).

    ``meta`` (JSON only): extra per-episode keys such as seed and steps. Returns the path written.
    """
    p = Path(path)
    if not episodes:
        raise ValueError("no episodes to save")
    eps = [np.asarray(e, dtype=np.float64) for e in episodes]
    for i, e in enumerate(eps):
        if e.ndim != 2 or e.shape[0] < 1:
            raise ValueError(f"episode {i} must be a non-empty (T, D) array, got shape {e.shape}")
    if len({e.shape[1] for e in eps}) != 1:
        raise ValueError("all episodes must have the same action dimension D")
    p.parent.mkdir(parents=True, exist_ok=True)
    suffix = p.suffix.lower()
    if suffix == ".npz":
        tmp = p.with_name(p.name + ".tmp.npz")
        np.savez_compressed(tmp, **{f"episode_{i:04d}": e for i, e in enumerate(eps)})
    elif suffix == ".json":
        tmp = p.with_name(p.name + ".tmp")
        items = []
        for i, e in enumerate(eps):
            item = dict(meta[i]) if meta is not None and i < len(meta) else {}
            item["actions"] = e.tolist()
            items.append(item)
        tmp.write_text(json.dumps({"episodes": items}))
    else:
        raise ValueError(f"demo file must end in .npz or .json, got {p.name!r}")
    os.replace(tmp, p)
    return p


def load_demos(path: str | Path) -> list[np.ndarray]:
    """Read a demo file with the reader ``safecontract calibrate`` uses: (T_i, D) float64 episodes."""
    from safecontract.formats import load_episodes

    return load_episodes(path)


@dataclass
class DemoSummary:
    """What record_demos did."""

    path: Path | None
    attempted: int
    kept: int
    successes: int
    frames: int
    wall_s: float
    records: list[dict[str, Any]]

    def format(self) -> str:
        where = str(self.path) if self.path else "(nothing written)"
        return (f"{self.successes}/{self.attempted} episodes succeeded; kept {self.kept} episodes, "
                f"{self.frames} frames -> {where} ({self.wall_s:.1f} s)")


#: Observation keys a LeRobotDataset of demos records (those the task's observations carry).
DATASET_OBSERVATION_KEYS = ("observation.state", "observation.environment_state")
#: One recorded episode: (summary record, (T, D) actions, observations by key).
Recorded = tuple[dict[str, Any], np.ndarray, dict[str, np.ndarray]]


def _record_worker(args: tuple[str, str, int, int | None, dict[str, Any], dict[str, Any], tuple[str, ...], bool]
                   ) -> Recorded:
    task_name, policy_spec, seed, exec_steps, policy_kw, task_kw, obs_keys, cameras = args
    task, policy = _local_pair(task_name, policy_spec, policy_kw, task_kw)
    try:
        ep = rollout_local(task, policy, seed, exec_steps=exec_steps, observation_keys=obs_keys, cameras=cameras)
    finally:
        task.close()
    return ep.record(), ep.actions, ep.observations


#: The scripted expert of each task: what demos are recorded with and the experiment's nominal row.
EXPERTS: dict[str, str] = {"pusht": "pusht-expert", "aloha-transfer-cube": "aloha-expert",
                           "aloha-insertion": "aloha-expert"}


def _local_pair(task_name: str, policy_spec: str | None, policy_kw: dict[str, Any],
                task_kw: dict[str, Any] | None = None) -> tuple[SimTask, Any]:
    """(task, expert policy) built in-process. Only scripted experts are supported here."""
    from safecontract.clients.tasks import make_task

    spec = policy_spec or EXPERTS.get(task_name)
    if spec == "pusht-expert":
        from safecontract.sim_server.policies.pusht_expert import PushTExpert

        policy = PushTExpert(**policy_kw)
    elif spec:
        # Other experts come from the policy factory of DESIGN.md (sim_server.policies.make_policy).
        try:
            from safecontract.sim_server.policies import make_policy  # type: ignore[attr-defined]
        except ImportError as exc:
            raise ValueError(f"no in-process policy {spec!r} for task {task_name!r}: {exc}") from exc
        # Task-specific experts (e.g. AlohaExpert(task=...)) need the task; the factory passes
        # only the options a policy accepts.
        policy = make_policy(spec, **{"task": task_name, **policy_kw})
    else:
        raise ValueError(f"no in-process expert for task {task_name!r}; name one with policy=...")
    task = make_task(task_name, **{"obs_keys": policy.metadata.get("obs_keys"), **(task_kw or {})})
    return task, policy


#: ``record_demos`` output formats: ``auto`` picks .npz / .json by the file suffix.
OUT_FORMATS = ("auto", "npz", "json", "lerobot")


def record_demos(task_name: str, episodes: int, seed: int, out: str | Path | None, *, keep_failed: bool = False,
                 exec_steps: int | None = None, workers: int = 1, policy: str | None = None,
                 policy_kw: dict[str, Any] | None = None, task_kw: dict[str, Any] | None = None,
                 progress: bool = True, out_format: str = "auto", cameras: bool = False,
                 repo_id: str | None = None) -> DemoSummary:
    """Record ``episodes`` expert episodes (seeds ``seed .. seed+episodes-1``) in-process.

    Keeps only successful episodes unless ``keep_failed``; writes ``out`` when given and at least one
    episode is kept: .npz or .json by suffix, or with ``out_format="lerobot"`` a LeRobotDataset folder
    of actions and observations (``cameras``: with rendered frames; ``repo_id``: its label).
    ``task_kw`` goes to the task constructor (e.g. ``max_steps``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if out_format not in OUT_FORMATS:
        raise ValueError(f"out_format must be one of {OUT_FORMATS}, got {out_format!r}")
    suffix = Path(out).suffix.lower() if out is not None else None
    # Checked before recording: a bad --out must not cost the whole recording.
    if out_format in ("npz", "json") and suffix is not None and suffix != f".{out_format}":
        raise ValueError(f"--format {out_format} needs an output ending in .{out_format}, got {str(out)!r}")
    if out_format == "auto" and suffix is not None and suffix not in (".npz", ".json"):
        raise ValueError(f"demo file must end in .npz or .json, got {str(out)!r} (a LeRobotDataset folder: "
                         "--format lerobot)")
    if out_format == "lerobot" and suffix in (".npz", ".json"):
        raise ValueError(f"a LeRobotDataset is a folder, not a {suffix} file: {str(out)!r}")
    if cameras and out_format != "lerobot":
        raise ValueError("camera frames are recorded only into a LeRobotDataset (out_format='lerobot')")
    lerobot = out_format == "lerobot"
    obs_keys = DATASET_OBSERVATION_KEYS if lerobot else ()
    t0 = time.perf_counter()
    jobs = [(task_name, policy or EXPERTS.get(task_name, ""), seed + i, exec_steps, dict(policy_kw or {}),
             dict(task_kw or {}), obs_keys, cameras) for i in range(episodes)]
    writer = None
    if out is not None and lerobot:
        from safecontract.lab.lerobot_dataset import LeRobotDatasetWriter

        # Opened before recording (a bad folder fails now); episodes are written as they come, so
        # camera frames are never all held in memory.
        writer = LeRobotDatasetWriter(out, task=task_name, repo_id=repo_id, cameras=cameras)
    results: list[tuple[dict[str, Any], np.ndarray]] = []
    bar = None

    def take(res: Recorded) -> None:
        record, actions, observations = res
        results.append((record, actions))
        if writer is not None and (keep_failed or record["success"]) and len(actions) > 0:
            writer.add_episode({"action": actions, **observations})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=sum(r["success"] for r, _ in results))

    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"demos {task_name}", unit="ep", dynamic_ncols=True)
    try:
        if workers == 1:
            task, pol = _local_pair(task_name, jobs[0][1], jobs[0][4], jobs[0][5])
            try:
                for job in jobs:
                    ep = rollout_local(task, pol, job[2], exec_steps=job[3], observation_keys=obs_keys,
                                       cameras=cameras)
                    take((ep.record(), ep.actions, ep.observations))
            finally:
                task.close()
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            from safecontract.clients.runner import stop_pool

            pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
            try:
                for res in pool.map(_record_worker, jobs):  # map keeps the seed order
                    take(res)
            except BaseException:  # Ctrl-C, SIGTERM, a failed episode: do not record the queued ones
                stop_pool(pool)
                raise
            pool.shutdown()
        kept = [(r, a) for r, a in results if (keep_failed or r["success"]) and len(a) > 0]
        path: Path | None = None
        if writer is not None and kept:
            path = writer.close([r for r, _ in kept])
        elif out is not None and kept and not lerobot:
            path = save_demos(out, [a for _, a in kept], [r for r, _ in kept])
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.abort()  # nothing kept, or an error: no half dataset is left behind
    return DemoSummary(path=path, attempted=len(results), kept=len(kept),
                       successes=sum(1 for r, _ in results if r["success"]),
                       frames=int(sum(len(a) for _, a in kept)), wall_s=time.perf_counter() - t0,
                       records=[r for r, _ in results])


def calibration_payload(task_name: str, episodes: Sequence[np.ndarray] | str | os.PathLike[str], *, alpha: float,
                        beta: float, seed: int = 0) -> dict[str, Any]:
    """The REST calibrate body for ``task_name``'s demos (msgpack-numpy: episodes stay arrays).

    ``episodes``: (T_i, D) action arrays, or a path that ``load_demos`` reads (.npz, .json, or a
    LeRobotDataset folder, whose ``action`` feature is used).

    envelope / joint_names / state_key come from the task's robot profile (clients/robot_profile.py):
    PushT's workspace or ALOHA's MJCF joint ranges, and the observation key holding the robot's
    position in action units (the proxy holds there before any action was executed).
    """
    from safecontract.clients.robot_profile import robot_profile_for

    prof = robot_profile_for(task_name)
    if isinstance(episodes, (str, os.PathLike)):
        episodes = load_demos(episodes)
    body: dict[str, Any] = {"episodes": [np.asarray(e, dtype=np.float64) for e in episodes], "alpha": float(alpha),
                            "beta": float(beta), "seed": int(seed),
                            "envelope": {"lower": [float(x) for x in prof["lower"]],
                                         "upper": [float(x) for x in prof["upper"]]},
                            "joint_names": list(prof["joint_names"])}
    if prof.get("state_key"):
        body["state_key"] = str(prof["state_key"])
    return body
