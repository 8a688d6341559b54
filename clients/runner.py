"""Episode runner: seeded episodes of a SimTask against an openpi-protocol policy URL.

The URL may be a policy server or the SafeContract proxy (same protocol). The robot side is the
REAL openpi-client: one ``WebsocketClientPolicy`` connection per episode (so a proxy session is an
episode, DESIGN.md), wrapped in ``ActionChunkBroker(policy, action_horizon=K)``, executing K steps
of each chunk. The first observation of an episode carries ``"reset": True, "seed": seed``.

Run folder ``DIR``:

* ``DIR/run.json``: the configuration, the first episode's server metadata, the robot profile;
* ``DIR/episodes.jsonl``: one JSON record per episode, appended and flushed as each one ends;
  the last record of an index wins. A rerun into the same folder skips the indices that already
  have a record without ``error`` (resume) and re-runs the errored ones;
* ``DIR/episodes/{index:05d}.npz``: ``executed_actions`` (T, D) (what was sent to the env),
  ``raw_actions`` (T, D) (the proxy's pre-enforcement actions when its ``safety`` report carries
  them, else the executed ones), ``coverage`` (T,) for PushT, ``chunk_start`` (T,) bool, one
  ``safety_<name>`` (T, ...) array per per-step array field of the safety report, and one
  ``obs_<key>`` (T, ...) float64 array per small numeric observation value (state vectors, not camera
  frames): its value before step t (at a chunk start, what the policy was sent). Through a proxy with
  sample dispersion on (``samples: N``), per chunk c: ``sample_actions`` (C, N, H, D) (the proxy's sample set of
  that chunk, row 0 the robot's raw chunk, missing samples NaN) and ``sample_dispersion_mmd``,
  ``sample_dispersion_entropy``, ``sample_received``, ``sample_extra_inferences``, ``sample_extra_wait_ms`` (C,);
  the record's ``safety.samples`` sums the cost (extra inferences, missing, median extra wait).

Episode ``i`` uses seed ``seed + i``. A dropped connection or server error ends the episode as a
failure with an ``error`` field; the run goes on with the next episode.

One episode is ``clients/episode.py`` (``run_episode``); reading a run folder back (records, arrays,
summaries) is ``clients/runfolder.py``; this module schedules episodes and writes ``run.json``.
"""

from __future__ import annotations

import json
import logging
import os
import time
import urllib.parse
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from safecontract.clients.episode import run_episode
from safecontract.clients.runfolder import CONFIG_FILE, EPISODE_DIR, INDEX_FILE, read_index, summarize
from safecontract.clients.tasks import SimTask, make_task
from safecontract.wire.json_safe import json_safe

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunConfig:
    """What to run. ``exec_steps=None``: K = the server metadata's ``action_horizon``."""

    task: str
    server: str  # ws://host:port[/path] or host:port
    episodes: int
    seed: int = 0
    out: str = "runs/sim"
    exec_steps: int | None = None
    proxy_api: str | None = None  # proxy REST base URL, for POST /v1/sessions/{id}/outcome
    workers: int = 1
    api_key: str | None = None  # openpi `Authorization: Api-Key` sent on the WebSocket handshake
    proxy_token: str | None = None  # REST token for the outcome POST (default $SAFECONTRACT_TOKEN);
    # kept apart from api_key: a proxy passes a robot's Api-Key header on to the upstream.
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    camera: bool = False  # send the task's rendered frame with each chunk's observation (dashboard)

    def validate(self) -> None:
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0, got {self.episodes}")
        if self.exec_steps is not None and self.exec_steps < 1:
            raise ValueError(f"--exec-steps must be >= 1, got {self.exec_steps}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        normalize_ws_url(self.server)
        if self.task_kwargs.get("shift"):
            from safecontract.clients.shifts import as_shift, check_task

            check_task(self.task, [as_shift(self.task_kwargs["shift"])])  # parses it too: bad text fails here

    @property
    def shift(self) -> str | None:
        """The canonical text of the world's shift (``task_kwargs["shift"]``), None in distribution."""
        from safecontract.clients.shifts import as_shift

        s = as_shift(self.task_kwargs.get("shift") or None)
        return None if s is None else str(s)


def normalize_ws_url(url: str) -> str:
    """``host:port`` -> ``ws://host:port``; ws:// and wss:// URLs pass unchanged."""
    u = url.strip()
    if not u:
        raise ValueError("server URL is empty")
    if "://" not in u:
        u = "ws://" + u
    parsed = urllib.parse.urlparse(u)
    if parsed.scheme not in ("ws", "wss") or not parsed.hostname:
        raise ValueError(f"server URL must look like ws://host:port, got {url!r}")
    return u


# ---------------------------------------------------------------------------------------------
# A run
# ---------------------------------------------------------------------------------------------
# Per-process tasks of worker processes, built on a run's first episode from the server metadata and
# kept per (task, kwargs, server URL): a pool shared by several runs never hands one policy's task
# (its observation type follows that policy's obs_keys) to another's episodes.
_WORKER_TASKS: dict[str, SimTask] = {}


def task_factory(name: str, kwargs: dict[str, Any]) -> Callable[[dict], SimTask]:
    """A builder of the task from the server metadata (the observation type follows its ``obs_keys``)."""
    def build(meta: dict) -> SimTask:
        kw = dict(kwargs)
        if isinstance(meta, dict) and meta.get("obs_keys") and "obs_keys" not in kw:
            kw["obs_keys"] = list(meta["obs_keys"])
        return make_task(name, **kw)
    return build


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued episodes and end the running ones' worker processes now (their episodes are
    not recorded: a resume runs them again). ``shutdown(cancel_futures=True)`` alone would wait for
    the running episodes to finish."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public API before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()


def _worker_episode(cfg: RunConfig, index: int) -> dict[str, Any]:
    key = json.dumps([cfg.task, cfg.task_kwargs, cfg.server], sort_keys=True, default=str)
    out = Path(cfg.out)
    rec, _WORKER_TASKS[key] = run_episode(_WORKER_TASKS.get(key), normalize_ws_url(cfg.server), index, cfg.seed + index,
                                    exec_steps=cfg.exec_steps, out_dir=out, proxy_api=cfg.proxy_api,
                                    api_key=cfg.api_key, proxy_token=cfg.proxy_token,
                                    task_factory=task_factory(cfg.task, cfg.task_kwargs), camera=cfg.camera)
    return rec


def check_same_shift(prev_config: dict[str, Any], cfg: RunConfig, out: Path) -> None:
    """ValueError when ``out``'s run.json config (``prev_config``) ran in another world than ``cfg``."""
    from safecontract.clients.shifts import as_shift

    kwargs = prev_config.get("task_kwargs")
    prev = as_shift((kwargs or {}).get("shift") or None) if isinstance(kwargs, dict) else None
    if (None if prev is None else str(prev)) != cfg.shift:
        raise ValueError(f"{out} holds a run with shift={prev and str(prev)!r}, not {cfg.shift!r}; "
                         "use another --out folder")


def write_run_json(cfg: RunConfig, out: Path, extra: dict[str, Any]) -> None:
    """Merge ``extra`` into ``DIR/run.json`` (atomic replace), with the config and package version."""
    from safecontract._version import __version__

    path = out / CONFIG_FILE
    prev: dict[str, Any] = {}
    if path.exists():
        try:
            prev = json.loads(path.read_text())
        except json.JSONDecodeError:
            prev = {}
    body = {**prev, "config": json_safe(asdict(cfg)), "version": __version__, "shift": cfg.shift,
            **json_safe(extra)}
    body.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(body, indent=2) + "\n")
    os.replace(tmp, path)


def run(cfg: RunConfig, *, progress: bool = True, executor: ProcessPoolExecutor | None = None) -> list[dict[str, Any]]:
    """Run (or resume) ``cfg``; returns the records of all ``cfg.episodes`` indices, in order.

    ``executor``: a process pool (``spawn`` context) to run the episodes in, shared by several runs so
    that each does not start (and import gym, the env, the client in) its own worker processes; by
    default a pool of ``cfg.workers`` processes is made for this run.
    Raises ValueError if ``cfg.out`` holds a run of another task or base seed.
    """
    cfg.validate()
    url = normalize_ws_url(cfg.server)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / EPISODE_DIR).mkdir(exist_ok=True)
    prev_cfg_path = out / CONFIG_FILE
    if prev_cfg_path.exists():
        try:
            prev = json.loads(prev_cfg_path.read_text()).get("config", {})
        except json.JSONDecodeError:
            prev = {}
        for key in ("task", "seed"):
            if key in prev and prev[key] != getattr(cfg, key):
                raise ValueError(f"{out} holds a run with {key}={prev[key]!r}, not {getattr(cfg, key)!r}; "
                                 "use another --out folder")
        check_same_shift(prev, cfg, out)
    done = {i: r for i, r in read_index(out).items() if not r.get("error") and r.get("seed") == cfg.seed + i}
    todo = [i for i in range(cfg.episodes) if i not in done]
    write_run_json(cfg, out, {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), desc=cfg.task, unit="ep", dynamic_ncols=True)
    n_success = sum(1 for i, r in done.items() if i < cfg.episodes and r.get("success"))
    results: dict[int, dict[str, Any]] = {i: r for i, r in done.items() if i < cfg.episodes}
    index_path = out / INDEX_FILE
    first_meta_written = False

    def record(rec: dict[str, Any]) -> None:
        nonlocal n_success, first_meta_written
        with index_path.open("a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
        results[rec["index"]] = rec
        n_success += int(bool(rec.get("success")))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{n_success}/{len(results)}")
        if rec.get("error"):
            log.warning("episode %d (seed %d) failed: %s", rec["index"], rec["seed"], rec["error"])

    try:
        if executor is None and (cfg.workers == 1 or len(todo) <= 1):
            task: SimTask | None = None
            factory = task_factory(cfg.task, cfg.task_kwargs)
            try:
                for i in todo:
                    rec, task = run_episode(task, url, i, cfg.seed + i, exec_steps=cfg.exec_steps, out_dir=out,
                                            proxy_api=cfg.proxy_api, api_key=cfg.api_key,
                                            proxy_token=cfg.proxy_token, task_factory=factory, camera=cfg.camera)
                    if not first_meta_written and task is not None:
                        write_run_json(cfg, out, {"robot_profile": task.robot_profile()})
                        first_meta_written = True
                    record(rec)
            finally:
                if task is not None:
                    task.close()
        else:
            import multiprocessing as mp

            # spawn: the parent may hold websocket threads; fork would copy them half-alive.
            own = executor is None
            pool = executor or ProcessPoolExecutor(max_workers=cfg.workers, mp_context=mp.get_context("spawn"))
            finished = False
            futures: dict[Any, int] = {}
            try:
                futures = {pool.submit(_worker_episode, cfg, i): i for i in todo}
                for fut in as_completed(futures):
                    i = futures[fut]
                    try:
                        rec = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a crashed worker fails one episode
                        rec = {"index": i, "seed": cfg.seed + i, "success": False, "steps": 0,
                               "error": f"worker failed: {type(exc).__name__}: {exc}"}
                    record(rec)
                finished = True
            finally:
                if not finished:  # Ctrl-C, SIGTERM or an error: not the queued episodes too (a resume runs them)
                    for fut in futures:
                        fut.cancel()
                    if own:
                        stop_pool(pool)
                elif own:
                    pool.shutdown()
            if not first_meta_written:
                try:
                    profile_task = make_task(cfg.task, **cfg.task_kwargs)
                    write_run_json(cfg, out, {"robot_profile": profile_task.robot_profile()})
                    profile_task.close()
                except ValueError as exc:
                    log.warning("could not record the robot profile: %s", exc)
    finally:
        if bar is not None:
            bar.close()
    ordered = [results[i] for i in range(cfg.episodes) if i in results]
    write_run_json(cfg, out, {"finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "summary": summarize(ordered)})
    return ordered
