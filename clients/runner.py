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
  them, else the executed ones), ``coverage`` (T,) for PushT, ``chunk_start`` (T,) bool, and one
  ``safety_<name>`` (T, ...) array per per-step array field of the safety report.

Episode ``i`` uses seed ``seed + i``. A dropped connection or server error ends the episode as a
failure with an ``error`` field; the run goes on with the next episode.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
import urllib.error
import urllib.parse
import urllib.request
import warnings
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.clients.tasks import SimTask, make_task
from safecontract.wire.json_safe import json_safe

log = logging.getLogger(__name__)

INDEX_FILE = "episodes.jsonl"
CONFIG_FILE = "run.json"
EPISODE_DIR = "episodes"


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

    def validate(self) -> None:
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0, got {self.episodes}")
        if self.exec_steps is not None and self.exec_steps < 1:
            raise ValueError(f"--exec-steps must be >= 1, got {self.exec_steps}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        normalize_ws_url(self.server)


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
# Outcome reporting to the proxy's REST API
# ---------------------------------------------------------------------------------------------
_warned: set[str] = set()


def _warn_once(key: str, msg: str) -> None:
    if key not in _warned:
        _warned.add(key)
        log.warning(msg)


def post_outcome(api_base: str, session_id: str, outcome: dict[str, Any], timeout_s: float = 5.0,
                 token: str | None = None) -> dict[str, Any] | None:
    """POST ``outcome`` to ``{api_base}/v1/sessions/{session_id}/outcome``; the answer when accepted.

    The proxy answers with its own session counts under "session" (alarms, holds, violations):
    the authoritative numbers, since the robot learns of an alarm one chunk late.

    token: the proxy's API token (mutating endpoints need it); default ``$SAFECONTRACT_TOKEN``.
    A 404 (endpoint or session unknown), a 401 and network errors are logged once and return False.
    """
    url = f"{api_base.rstrip('/')}/v1/sessions/{urllib.parse.quote(str(session_id), safe='')}/outcome"
    data = json.dumps(json_safe(outcome)).encode()
    headers = {"Content-Type": "application/json"}
    token = token or os.environ.get("SAFECONTRACT_TOKEN")
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=data, method="POST", headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            if not 200 <= resp.status < 300:
                return None
            try:
                answer = json.loads(resp.read() or b"{}")
            except json.JSONDecodeError:
                answer = {}
            return answer if isinstance(answer, dict) else {}
    except urllib.error.HTTPError as exc:
        if exc.code == 404:
            _warn_once("404", f"proxy API answered 404 for {url}; outcomes are not recorded by the proxy")
        else:
            _warn_once(f"http{exc.code}", f"proxy API answered {exc.code} for {url}")
        return None
    except (urllib.error.URLError, OSError, TimeoutError) as exc:
        _warn_once("net", f"cannot reach the proxy API at {api_base}: {exc}")
        return None


# ---------------------------------------------------------------------------------------------
# One episode
# ---------------------------------------------------------------------------------------------
@dataclass
class _SafetyTally:
    """Counts over the chunk reports (``response["safety"]``) of one episode."""

    chunks: int = 0
    holds: int = 0
    alarms: int = 0
    modified_steps: int = 0
    violations: Counter = field(default_factory=Counter)
    hold_reasons: Counter = field(default_factory=Counter)
    last_detector: dict[str, Any] | None = None
    last_monitors: dict[str, Any] | None = None

    def add(self, report: dict[str, Any]) -> None:
        self.chunks += 1
        self.holds += int(bool(report.get("held", False)))
        self.alarms += int(bool(report.get("alarm", False)))
        try:
            self.modified_steps += int(report.get("modified_steps", 0) or 0)
        except (TypeError, ValueError):
            pass
        if report.get("held") and report.get("hold_reason"):
            self.hold_reasons[str(report["hold_reason"])] += 1
        counts = report.get("violation_counts")
        if isinstance(counts, dict):
            for kind, n in counts.items():
                try:
                    self.violations[str(kind)] += int(n)
                except (TypeError, ValueError):
                    continue
        elif isinstance(report.get("violations"), list):
            for v in report["violations"]:
                if isinstance(v, dict) and "kind" in v:
                    self.violations[str(v["kind"])] += 1
        if isinstance(report.get("detector"), dict):
            self.last_detector = json_safe(report["detector"])
        if isinstance(report.get("monitors"), dict):
            self.last_monitors = json_safe(report["monitors"])

    def to_dict(self) -> dict[str, Any]:
        return {"chunks": self.chunks, "holds": self.holds, "alarms": self.alarms,
                "modified_steps": self.modified_steps, "violations": dict(self.violations),
                "violations_total": int(sum(self.violations.values())), "hold_reasons": dict(self.hold_reasons),
                "detector": self.last_detector, "monitors": self.last_monitors}


def _split_safety(safety: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A broker-sliced safety entry -> (per-step array fields, the rest). Nested dicts flatten with '.'."""
    arrays: dict[str, np.ndarray] = {}
    rest: dict[str, Any] = {}
    for k, v in safety.items():
        if isinstance(v, np.ndarray):
            arrays[str(k)] = v
        elif isinstance(v, np.generic):
            # ActionChunkBroker turns a (H,) array into a numpy scalar for each step.
            arrays[str(k)] = np.asarray(v)
        else:
            rest[str(k)] = v
    return arrays, rest


def run_episode(task: SimTask, url: str, index: int, seed: int, *, exec_steps: int | None, out_dir: Path,
                proxy_api: str | None = None, api_key: str | None = None, proxy_token: str | None = None,
                task_factory: Callable[[dict], SimTask] | None = None) -> tuple[dict[str, Any], SimTask]:
    """Run one episode over a fresh connection; write its npz; return (JSON record, task).

    ``task_factory(metadata)`` builds the task on first use when ``task`` is None (the observation
    type follows the server's metadata ``obs_keys``).
    """
    from openpi_client.action_chunk_broker import ActionChunkBroker
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    t0 = time.perf_counter()
    record: dict[str, Any] = {"index": int(index), "seed": int(seed), "success": False, "steps": 0,
                              "coverage": None, "max_coverage": None}
    executed: list[np.ndarray] = []
    raw: list[np.ndarray] = []
    coverage: list[float] = []
    chunk_start: list[bool] = []
    step_fields: dict[str, list[np.ndarray]] = {}
    tally = _SafetyTally()
    saw_safety = False
    session_id: str | None = None
    client = None
    info: dict[str, Any] = {}
    ended = False  # False only while a KeyboardInterrupt (or similar) unwinds: then post nothing
    try:
        with warnings.catch_warnings():
            # openpi-client calls websockets' connect() without a context manager (known, harmless).
            warnings.filterwarnings("ignore", message="connect\\(\\) must be used", category=DeprecationWarning)
            client = WebsocketClientPolicy(url, None, api_key=api_key)
        meta = client.get_server_metadata() or {}
        record["server_policy"] = meta.get("policy") if isinstance(meta, dict) else None
        safety_meta = meta.get("safety") if isinstance(meta, dict) else None
        if isinstance(safety_meta, dict) and safety_meta.get("session_id") is not None:
            session_id = str(safety_meta["session_id"])
            record["session_id"] = session_id
        k = exec_steps if exec_steps is not None else meta.get("action_horizon")
        if k is None:
            raise ValueError("the server metadata has no action_horizon; pass --exec-steps K")
        k = int(k)
        record["exec_steps"] = k
        if task is None:
            if task_factory is None:
                raise ValueError("run_episode needs a task or a task_factory")
            task = task_factory(meta)
        broker = ActionChunkBroker(client, action_horizon=k)
        obs = dict(task.reset(seed))
        obs["reset"] = True
        obs["seed"] = int(seed)
        done = False
        t = 0
        while not done and t < task.max_steps:
            result = broker.infer(obs)
            action = np.asarray(result["actions"], dtype=np.float64).reshape(-1)
            if action.shape != (task.action_dim,):
                raise ValueError(f"server sent actions of shape {np.shape(result['actions'])} per step, "
                                 f"expected ({task.action_dim},)")
            start = t % k == 0
            raw_a = action
            safety = result.get("safety") if isinstance(result, dict) else None
            if isinstance(safety, dict):
                saw_safety = True
                arrays, rest = _split_safety(safety)
                if start:
                    tally.add(rest)
                if "raw_actions" in arrays:
                    raw_a = np.asarray(arrays.pop("raw_actions"), dtype=np.float64).reshape(-1)
                for name, arr in arrays.items():
                    step_fields.setdefault(name, []).append(np.asarray(arr))
            obs, done, info = task.step(action)
            executed.append(action)
            raw.append(raw_a)
            chunk_start.append(start)
            if "coverage" in info:
                coverage.append(float(info["coverage"]))
            t += 1
        record["success"] = bool(info.get("success", False))
        ended = True
    except Exception as exc:  # noqa: BLE001 - any failure ends this episode only; it is recorded
        record["success"] = False
        record["error"] = f"{type(exc).__name__}: {exc}".strip()[:2000]
        ended = True
    finally:
        record["steps"] = len(executed)
        if coverage:
            record["coverage"] = coverage[-1]
            record["max_coverage"] = max(coverage)
        # Report the outcome while the session (= this connection) is still open on the proxy.
        if ended and session_id is not None and proxy_api:
            answer = post_outcome(proxy_api, session_id, token=proxy_token, outcome={
                "success": record["success"], "steps": record["steps"], "coverage": record["coverage"]})
            record["outcome_posted"] = answer is not None
            proxy_session = (answer or {}).get("session")
            if isinstance(proxy_session, dict):
                record["proxy_session"] = json_safe(proxy_session)
        if client is not None:
            ws = getattr(client, "_ws", None)  # openpi-client 0.1.2 has no close(); close the socket
            try:
                if ws is not None:
                    ws.close()
            except Exception:  # noqa: BLE001 - already closed / broken
                pass
    record["wall_s"] = round(time.perf_counter() - t0, 4)
    record["safety"] = tally.to_dict() if saw_safety else None
    if record["safety"] is not None and isinstance(record.get("proxy_session"), dict):
        # The proxy's alarm count wins: the robot learns of an alarm one chunk late, so it never
        # hears of one raised on the episode's last chunk; the proxy has observed that chunk too.
        record["safety"]["alarms"] = int(record["proxy_session"].get("alarms", record["safety"]["alarms"]))
    dim = task.action_dim if task is not None else 0
    n = len(executed)
    arrays_out: dict[str, np.ndarray] = {
        "executed_actions": np.asarray(executed, dtype=np.float64).reshape(n, dim),
        "raw_actions": np.asarray(raw, dtype=np.float64).reshape(n, dim),
        "chunk_start": np.asarray(chunk_start, dtype=bool),
    }
    if coverage:
        arrays_out["coverage"] = np.asarray(coverage, dtype=np.float64)
    for name, vals in step_fields.items():
        if len(vals) == len(executed):  # only fields present at every step line up with the actions
            try:
                arrays_out[f"safety_{name}"] = np.stack(vals)
            except ValueError:
                continue
    rel = f"{EPISODE_DIR}/{index:05d}.npz"
    (out_dir / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f"{rel}.tmp.npz"
    np.savez_compressed(tmp, **arrays_out)
    os.replace(tmp, out_dir / rel)  # atomic: a reader never sees a half-written episode
    record["npz"] = rel
    return json_safe(record), task


# ---------------------------------------------------------------------------------------------
# A run
# ---------------------------------------------------------------------------------------------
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


# Per-process task for worker processes (built on the first episode from the server metadata).
_WORKER_TASK: SimTask | None = None


def _task_factory(name: str, kwargs: dict[str, Any]) -> Callable[[dict], SimTask]:
    def build(meta: dict) -> SimTask:
        kw = dict(kwargs)
        if isinstance(meta, dict) and meta.get("obs_keys") and "obs_keys" not in kw:
            kw["obs_keys"] = list(meta["obs_keys"])
        return make_task(name, **kw)
    return build


def _worker_episode(cfg: RunConfig, index: int) -> dict[str, Any]:
    global _WORKER_TASK
    out = Path(cfg.out)
    rec, _WORKER_TASK = run_episode(_WORKER_TASK, normalize_ws_url(cfg.server), index, cfg.seed + index,
                                    exec_steps=cfg.exec_steps, out_dir=out, proxy_api=cfg.proxy_api,
                                    api_key=cfg.api_key, proxy_token=cfg.proxy_token,
                                    task_factory=_task_factory(cfg.task, cfg.task_kwargs))
    return rec


def _write_run_json(cfg: RunConfig, out: Path, extra: dict[str, Any]) -> None:
    from safecontract._version import __version__

    path = out / CONFIG_FILE
    prev: dict[str, Any] = {}
    if path.exists():
        try:
            prev = json.loads(path.read_text())
        except json.JSONDecodeError:
            prev = {}
    body = {**prev, "config": json_safe(asdict(cfg)), "version": __version__, **json_safe(extra)}
    body.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(body, indent=2) + "\n")
    os.replace(tmp, path)


def run(cfg: RunConfig, *, progress: bool = True) -> list[dict[str, Any]]:
    """Run (or resume) ``cfg``; returns the records of all ``cfg.episodes`` indices, in order.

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
    done = {i: r for i, r in read_index(out).items() if not r.get("error") and r.get("seed") == cfg.seed + i}
    todo = [i for i in range(cfg.episodes) if i not in done]
    _write_run_json(cfg, out, {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})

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
        if cfg.workers == 1 or len(todo) <= 1:
            task: SimTask | None = None
            factory = _task_factory(cfg.task, cfg.task_kwargs)
            try:
                for i in todo:
                    rec, task = run_episode(task, url, i, cfg.seed + i, exec_steps=cfg.exec_steps, out_dir=out,
                                            proxy_api=cfg.proxy_api, api_key=cfg.api_key,
                                            proxy_token=cfg.proxy_token, task_factory=factory)
                    if not first_meta_written and task is not None:
                        _write_run_json(cfg, out, {"robot_profile": task.robot_profile()})
                        first_meta_written = True
                    record(rec)
            finally:
                if task is not None:
                    task.close()
        else:
            import multiprocessing as mp

            # spawn: the parent may hold websocket threads; fork would copy them half-alive.
            with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(_worker_episode, cfg, i): i for i in todo}
                for fut in as_completed(futures):
                    i = futures[fut]
                    try:
                        rec = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a crashed worker fails one episode
                        rec = {"index": i, "seed": cfg.seed + i, "success": False, "steps": 0,
                               "error": f"worker failed: {type(exc).__name__}: {exc}"}
                    record(rec)
            if not first_meta_written:
                try:
                    profile_task = make_task(cfg.task, **cfg.task_kwargs)
                    _write_run_json(cfg, out, {"robot_profile": profile_task.robot_profile()})
                    profile_task.close()
                except ValueError as exc:
                    log.warning("could not record the robot profile: %s", exc)
    finally:
        if bar is not None:
            bar.close()
    ordered = [results[i] for i in range(cfg.episodes) if i in results]
    _write_run_json(cfg, out, {"finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "summary": summarize(ordered)})
    return ordered
