"""Episodes as Ray tasks: the runner's episode function, scheduled on a Ray cluster.

``run_ray(cfg)`` has the semantics of ``runner.run(cfg)`` (same run folder, same resume rule: an index
with a record without ``error`` and the right seed is skipped), but every episode is one Ray task
calling ``episode.run_episode`` against ``cfg.server``. The task writes its npz into a private temporary
folder and returns the bytes with the record; the driver writes both into the run folder. So workers
need no shared file system, only a route to the proxy URL (the experiment's proxies listen on loopback:
that is a single-machine cluster, e.g. ``ray.init(num_cpus=...)`` or ``ray start --head`` here).

``connect(address)`` joins (or starts, for ``"local"``) a cluster unless Ray is initialised already.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from safecontract.clients.episode import run_episode
from safecontract.clients.runfolder import CONFIG_FILE, EPISODE_DIR, INDEX_FILE, read_index, summarize
from safecontract.clients.runner import RunConfig, check_same_shift, normalize_ws_url, task_factory
from safecontract.clients.runner import write_run_json as _runner_write_run_json
from safecontract.clients.tasks import make_task

log = logging.getLogger(__name__)

# One task object per Ray worker process and task configuration (gym/MuJoCo set-up is the slow part).
_TASKS: dict[str, Any] = {}


def connect(address: str | None, *, num_cpus: int | None = None) -> bool:
    """Initialise Ray for `address` ("local" = a new local instance, else ray.init(address=...)).

    num_cpus: CPUs of a new local instance (bounds how many episodes run at once); ignored when joining.

    Returns True when this call initialised Ray (the caller shuts it down), False when it was already up.
    """
    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address and address != "local":
        kwargs["address"] = address
    elif num_cpus is not None:
        kwargs["num_cpus"] = int(num_cpus)
    # Workers must render headless like the driver (MuJoCo reads MUJOCO_GL at import).
    env = {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
    if env:
        kwargs["runtime_env"] = {"env_vars": env}
    ray.init(**kwargs)
    return True


def _episode(cfg_dict: dict[str, Any], index: int) -> tuple[dict[str, Any], bytes]:
    """One episode (runs inside a Ray worker): (JSON record, npz bytes)."""
    cfg = RunConfig(**cfg_dict)
    key = json.dumps([cfg.task, cfg.task_kwargs], sort_keys=True)

    factory = task_factory(cfg.task, cfg.task_kwargs)

    with tempfile.TemporaryDirectory(prefix="safecontract-ray-") as tmp:
        rec, task = run_episode(_TASKS.get(key), normalize_ws_url(cfg.server), index, cfg.seed + index,
                                exec_steps=cfg.exec_steps, out_dir=Path(tmp), proxy_api=cfg.proxy_api,
                                api_key=cfg.api_key, proxy_token=cfg.proxy_token, task_factory=factory,
                                camera=cfg.camera)
        if task is not None:
            _TASKS[key] = task
        data = (Path(tmp) / rec["npz"]).read_bytes()
    return rec, data


def _write_run_json(cfg: RunConfig, out: Path, extra: dict[str, Any]) -> None:
    """run.json exactly as the runner writes it, marked backend = ray."""
    _runner_write_run_json(cfg, out, {**extra, "backend": "ray"})


def run_ray(cfg: RunConfig, *, progress: bool = True, address: str | None = None) -> list[dict[str, Any]]:
    """Run (or resume) ``cfg`` with one Ray task per episode; returns the records in index order.

    Ray must be initialised (``connect``), unless ``address`` is given (then this call connects and
    leaves Ray running for the caller). Raises ValueError if ``cfg.out`` holds a run of another task/seed.
    """
    import ray

    if address is not None:
        connect(address)
    if not ray.is_initialized():
        raise ValueError("Ray is not initialised: call ray_backend.connect(address) first")
    cfg.validate()
    out = Path(cfg.out)
    (out / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
    prev_path = out / CONFIG_FILE
    if prev_path.exists():
        try:
            prev = json.loads(prev_path.read_text()).get("config", {})
        except json.JSONDecodeError:
            prev = {}
        for key in ("task", "seed"):
            if key in prev and prev[key] != getattr(cfg, key):
                raise ValueError(f"{out} holds a run with {key}={prev[key]!r}, not {getattr(cfg, key)!r}; "
                                 "use another --out folder")
        check_same_shift(prev, cfg, out)
    done = {i: r for i, r in read_index(out).items()
            if not r.get("error") and r.get("seed") == cfg.seed + i and i < cfg.episodes}
    todo = [i for i in range(cfg.episodes) if i not in done]
    _write_run_json(cfg, out, {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})

    remote = ray.remote(num_cpus=1, max_retries=0)(_episode)
    cfg_dict = asdict(cfg)
    pending = {remote.remote(cfg_dict, i): i for i in todo}
    results: dict[int, dict[str, Any]] = dict(done)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=len(done), desc=f"{cfg.task} (ray)", unit="ep", dynamic_ncols=True)
    index_path = out / INDEX_FILE
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            i = pending.pop(ref)
            try:
                rec, data = ray.get(ref)
                rel = rec["npz"]
                tmp = out / f"{rel}.tmp.npz"
                tmp.write_bytes(data)
                os.replace(tmp, out / rel)  # atomic, as the runner does
            except Exception as exc:  # noqa: BLE001 - a lost worker fails one episode, like the runner's pool
                rec = {"index": i, "seed": cfg.seed + i, "success": False, "steps": 0,
                       "error": f"ray task failed: {type(exc).__name__}: {exc}"[:2000]}
            with index_path.open("a") as f:
                f.write(json.dumps(rec) + "\n")
                f.flush()
                os.fsync(f.fileno())
            results[i] = rec
            if rec.get("error"):
                log.warning("episode %d (seed %d) failed: %s", i, cfg.seed + i, rec["error"])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{sum(1 for r in results.values() if r.get('success'))}/{len(results)}")
    finally:
        if bar is not None:
            bar.close()
        for ref in pending:
            ray.cancel(ref, force=True)
    extra: dict[str, Any] = {}
    try:
        task = make_task(cfg.task, **cfg.task_kwargs)
        extra["robot_profile"] = task.robot_profile()
        task.close()
    except ValueError as exc:
        log.warning("could not record the robot profile: %s", exc)
    ordered = [results[i] for i in range(cfg.episodes) if i in results]
    _write_run_json(cfg, out, {**extra, "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "summary": summarize(ordered)})
    return ordered


__all__ = ["connect", "run_ray"]
