"""One episode of a SimTask over a fresh openpi-client connection, and its outcome POST to the proxy.

``run_episode`` is the robot side of DESIGN.md "Episode boundaries through the proxy": one
``WebsocketClientPolicy`` per episode (a proxy session = an episode) wrapped in
``ActionChunkBroker(policy, action_horizon=K)``; the first observation carries ``"reset": True`` and
``"seed"``. It writes ``DIR/episodes/NNNNN.npz`` (format: ``clients/runner.py``) and returns the JSON
record. ``post_outcome`` reports the outcome while the session is still open; the proxy's answer
carries its authoritative counts (alarms, holds, violations).
"""

from __future__ import annotations

import json
import logging
import os
import time
import urllib.error
import urllib.parse
import urllib.request
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.clients.runfolder import EPISODE_DIR
from safecontract.clients.tasks import SimTask
from safecontract.wire.json_safe import json_safe

log = logging.getLogger(__name__)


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
    if not url.startswith(("http://", "https://")):
        _warn_once("scheme", f"proxy API {api_base!r} is not an http(s) URL; outcomes are not recorded by the proxy")
        return None
    req = urllib.request.Request(url, data=data, method="POST", headers=headers)  # noqa: S310 (http(s) checked above)
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:  # noqa: S310 (http(s) checked above)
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
#: npz key prefix of a recorded observation value: ``obs_observation.state`` (T, S) = the value of
#: ``observation.state`` the robot held before executing step t (at a chunk start: what the policy saw).
OBSERVATION_PREFIX = "obs_"
#: Observation values up to this many elements are recorded (state vectors; camera frames are not).
MAX_RECORDED_OBSERVATION_SIZE = 256


def _record_observation(observed: dict[str, list[np.ndarray]], obs: dict[str, Any], t: int) -> None:
    """Append step ``t``'s small real-valued observation arrays (float64) to ``observed`` (key -> list). A key
    that a step lacks, or whose shape changes, stops being recorded (it would not line up with the steps)."""
    for key, value in obs.items():
        if (not isinstance(value, np.ndarray) or value.size > MAX_RECORDED_OBSERVATION_SIZE
                or value.dtype.kind not in "fiu"):
            continue
        vals = observed.get(key)
        if vals is None:
            if t == 0:
                observed[key] = [np.asarray(value, dtype=np.float64).copy()]
            continue
        if len(vals) == t and value.shape == vals[0].shape:
            vals.append(np.asarray(value, dtype=np.float64).copy())


#: npz keys of sample dispersion (the proxy's ``samples: N``), one row per chunk: the proxy's (N, H, D) sample set
#: (row 0 the robot's raw chunk, a missing sample NaN) and its per-chunk ``safety["samples"]`` numbers.
SAMPLE_ACTIONS = "sample_actions"
SAMPLE_FIELDS = ("sample_dispersion_mmd", "sample_dispersion_entropy", "received", "extra_inferences",
                 "extra_wait_ms")


class _LastAnswer:
    """The policy ActionChunkBroker calls: the client, keeping the last whole (unsliced) answer."""

    def __init__(self, client: Any) -> None:
        self.client = client
        self.last: dict[str, Any] | None = None

    def infer(self, obs: dict) -> dict:
        self.last = self.client.infer(obs)
        return self.last

    def reset(self) -> None:
        self.client.reset()


@dataclass
class SampleRecord:
    """Sample dispersion per chunk (``safety["samples"]`` and ``safety["sample_actions"]`` of each whole answer)."""

    sets: list[np.ndarray | None] = field(default_factory=list)     # (N, H, D) per chunk, None without samples
    fields: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in SAMPLE_FIELDS})

    def add(self, safety: Any) -> None:
        cost = safety.get("samples") if isinstance(safety, dict) else None
        acts = safety.get(SAMPLE_ACTIONS) if isinstance(safety, dict) else None
        ok = isinstance(cost, dict) and isinstance(acts, np.ndarray) and acts.ndim == 3
        self.sets.append(np.asarray(acts, dtype=np.float64).transpose(1, 0, 2) if ok else None)  # type: ignore[union-attr]
        for k in SAMPLE_FIELDS:
            v = cost.get(k) if ok else None  # type: ignore[union-attr]
            self.fields[k].append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan)

    def arrays(self) -> dict[str, np.ndarray]:
        """The npz arrays (``SAMPLE_ACTIONS`` (C, N, H, D), ``sample_<field>`` (C,)); empty without samples."""
        shapes = {a.shape for a in self.sets if a is not None}
        if len(shapes) != 1:   # none, or sets of several shapes (cannot be stacked): record none
            return {}
        shape = shapes.pop()
        out = {SAMPLE_ACTIONS: np.stack([np.full(shape, np.nan) if a is None else a for a in self.sets])}
        for k, v in self.fields.items():
            out[k if k.startswith("sample_") else f"sample_{k}"] = np.asarray(v, dtype=np.float64)
        return out

    def summary(self) -> dict[str, Any] | None:
        """The episode's sample cost: n, chunks with samples, extra inferences per chunk, missing samples,
        median extra wait (ms) and the per-chunk dispersion maxima; None without samples."""
        n_sets = [a.shape[0] for a in self.sets if a is not None]
        if not n_sets:
            return None
        f = {k: np.asarray(v, dtype=np.float64) for k, v in self.fields.items()}
        have = np.asarray([a is not None for a in self.sets])

        def finite_max(x: np.ndarray) -> float | None:
            x = x[np.isfinite(x)]
            return float(x.max()) if x.size else None

        n = int(max(n_sets))
        return {"n": n, "chunks": int(have.sum()),
                "extra_inferences": int(np.nansum(f["extra_inferences"])),
                "missing": int(have.sum() * n - np.nansum(f["received"][have])),
                "extra_wait_ms_median": float(np.nanmedian(f["extra_wait_ms"][have])),
                "sample_dispersion_mmd_max": finite_max(f["sample_dispersion_mmd"]),
                "sample_dispersion_entropy_max": finite_max(f["sample_dispersion_entropy"])}


@dataclass
class SafetyTally:
    """Counts over the chunk reports (``response["safety"]``) of one episode.

    ``first_alarm_step``: the episode step at which the robot executed the first action of the first
    chunk whose report carried ``alarm`` (the robot's own knowledge time; the detector may have
    fired one chunk earlier, since a proxy answers before it observes). None: no alarm reached the robot.
    """

    chunks: int = 0
    holds: int = 0
    alarms: int = 0
    modified_steps: int = 0
    first_alarm_step: int | None = None
    violations: Counter = field(default_factory=Counter)
    hold_reasons: Counter = field(default_factory=Counter)
    last_detector: dict[str, Any] | None = None
    last_monitors: dict[str, Any] | None = None

    def add(self, report: dict[str, Any], step: int | None = None) -> None:
        """Count one chunk's report; ``step`` = the episode step of the chunk's first executed action."""
        self.chunks += 1
        self.holds += int(bool(report.get("held", False)))
        alarm = bool(report.get("alarm", False))
        self.alarms += int(alarm)
        if alarm and self.first_alarm_step is None and step is not None:
            self.first_alarm_step = int(step)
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
                "modified_steps": self.modified_steps, "first_alarm_step": self.first_alarm_step,
                "violations": dict(self.violations),
                "violations_total": int(sum(self.violations.values())), "hold_reasons": dict(self.hold_reasons),
                "detector": self.last_detector, "monitors": self.last_monitors}


def split_safety(safety: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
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
                task_factory: Callable[[dict], SimTask] | None = None,
                camera: bool = False) -> tuple[dict[str, Any], SimTask]:
    """Run one episode over a fresh connection; write its npz; return (JSON record, task).

    ``task_factory(metadata)`` builds the task on first use when ``task`` is None (the observation
    type follows the server's metadata ``obs_keys``). ``camera``: every observation that starts a
    chunk (the only ones the broker sends) also carries the task's rendered frame under its
    ``camera_key`` (``tasks.camera_frame``), for the proxy's dashboard; other steps render nothing.
    """
    from openpi_client.action_chunk_broker import ActionChunkBroker
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from safecontract.clients.tasks import camera_frame

    t0 = time.perf_counter()
    record: dict[str, Any] = {"index": int(index), "seed": int(seed), "success": False, "steps": 0,
                              "coverage": None, "max_coverage": None}
    executed: list[np.ndarray] = []
    raw: list[np.ndarray] = []
    coverage: list[float] = []
    chunk_start: list[bool] = []
    step_fields: dict[str, list[np.ndarray]] = {}
    observed: dict[str, list[np.ndarray]] = {}   # the small numeric observation values before each step
    tally = SafetyTally()
    sampled = SampleRecord()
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
        answers = _LastAnswer(client)   # the whole answer of each chunk (the broker hands out slices)
        broker = ActionChunkBroker(answers, action_horizon=k)
        obs = dict(task.reset(seed))
        obs["reset"] = True
        obs["seed"] = int(seed)
        done = False
        t = 0
        while not done and t < task.max_steps:
            if camera and t % k == 0:
                frame = camera_frame(task)
                if frame is not None and frame[0] not in obs:
                    obs = {**obs, frame[0]: frame[1]}
            _record_observation(observed, obs, t)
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
                arrays, rest = split_safety(safety)
                if start:
                    tally.add(rest, step=t)
                    sampled.add(answers.last.get("safety") if isinstance(answers.last, dict) else None)
                arrays.pop(SAMPLE_ACTIONS, None)   # recorded whole per chunk (sampled), not per step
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
    # The world the robot ran in (clients/shifts.py): None in distribution; the policy never hears of it.
    shift = getattr(task, "shift", None)
    record["shift"] = None if shift is None else str(shift)
    if getattr(task, "shift_events", None):
        record["shift_events"] = json_safe(task.shift_events)  # type: ignore[union-attr]
    record["safety"] = tally.to_dict() if saw_safety else None
    if record["safety"] is not None:
        sample_summary = sampled.summary()
        if sample_summary is not None:
            record["safety"]["samples"] = sample_summary
    if record["safety"] is not None:
        # Steps the robot executed that differ from what the policy asked (enforcement or a hold):
        # NaN raw steps (held) count as modified; under monitor mode this is 0.
        ex, rw = np.asarray(executed, dtype=np.float64), np.asarray(raw, dtype=np.float64)
        record["safety"]["executed_modified_steps"] = int(np.count_nonzero(np.any(ex != rw, axis=-1))) if ex.size else 0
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
    for key, vals in observed.items():
        if len(vals) == n:   # a key every step carried (the state vectors; never the camera frames)
            arrays_out[f"{OBSERVATION_PREFIX}{key}"] = np.stack(vals)
    if len(sampled.sets) == int(np.count_nonzero(chunk_start)):   # one row per chunk the robot started
        arrays_out.update(sampled.arrays())
    rel = f"{EPISODE_DIR}/{index:05d}.npz"
    (out_dir / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f"{rel}.tmp.npz"
    np.savez_compressed(tmp, **arrays_out)
    os.replace(tmp, out_dir / rel)  # atomic: a reader never sees a half-written episode
    record["npz"] = rel
    return json_safe(record), task
