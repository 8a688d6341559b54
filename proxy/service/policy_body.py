"""The body of ``POST /v1/contracts/{name}/calibrate-policy``: a policy's own in-distribution rollouts, as the
proxy saw them, into ``policy_alarm.calibrate_policy_alarm`` arguments. Anything wrong is a 422 (``JobError``)
that says what. Runs inside the job (a worker thread or process), never on the event loop.

Keys: ``policy`` (required: the policy the rollouts are of; a name, stored with the alarm), ``episodes``
(required: ``[{"success": bool, "chunks": [[[..], ..], ..], "executed": [K, ..], "observations": [{key:
[..]}, ..], "states": [[..], ..]}]``, the chunk records of ``POST /v1/monitors/select``; ``states`` default to
``observations[contract.state_key]``), ``monitor`` (the metric that raises the alarm, default
``dynamics_residual``), ``beta`` (0..1 open, default 0.1), ``fallback`` (``"all"``, default: all in-distribution
rollouts when the successes are too few, with a warning; ``"none"``: stay on the successes), ``folds`` (the
cross-fitting's, 2..20, default 5), ``seed`` (int >= 0), ``observation_keys`` (which observation keys the
fitted families read; default every key of every chunk's observation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from safecontract.proxy.service.jobs import JobError

POLICY_KEYS = frozenset({"policy", "episodes", "monitor", "beta", "fallback", "folds", "seed", "observation_keys"})
EPISODE_KEYS = frozenset({"success", "chunks", "executed", "observations", "states", "received_at", "id", "seed",
                          "steps"})
MAX_NAME_CHARS = 256
_STRING = {"type": "string", "minLength": 1, "maxLength": MAX_NAME_CHARS}

OPENAPI_REQUEST_BODY: dict[str, Any] = {
    "required": True,
    "description": "a policy's in-distribution rollouts as chunk records (proxy/service/policy_body.py)",
    "content": {"application/json": {"schema": {
        "type": "object", "required": ["policy", "episodes"], "additionalProperties": False,
        "properties": {
            "policy": _STRING,
            "episodes": {"type": "array", "minItems": 2, "items": {
                "type": "object", "required": ["success", "chunks"], "properties": {
                    "success": {"type": "boolean"},
                    "chunks": {"type": "array", "minItems": 1, "items": {"type": "array"}},
                    "executed": {"type": "array", "items": {"type": "integer", "minimum": 1}},
                    "observations": {"type": "array"},
                    "states": {"type": "array"}}}},
            "monitor": _STRING,
            "beta": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1},
            "fallback": {"type": "string", "enum": ["all", "none"]},
            "folds": {"type": "integer", "minimum": 2, "maximum": 20},
            "seed": {"type": "integer", "minimum": 0},
            "observation_keys": {"type": "array", "items": _STRING}}}}},
}


def _string(body: Mapping[str, Any], key: str, default: str | None = None) -> str | None:
    v = body.get(key, default)
    if v is None:
        return None
    if not isinstance(v, str) or not 1 <= len(v) <= MAX_NAME_CHARS:
        raise JobError(422, f"{key} must be a string of 1..{MAX_NAME_CHARS} characters")
    return v


#: ``POST /v1/contracts/{name}/calibrate-policy/sessions``: the keys above but ``episodes`` (the proxy reads them
#: from its recorded rollouts), and which stored sessions: started at or after ``since`` (Unix s), the newest
#: ``limit`` episodes.
SESSIONS_KEYS = (POLICY_KEYS - {"episodes"}) | {"since", "limit"}
MAX_STORED_EPISODES = 10_000

SESSIONS_REQUEST_BODY: dict[str, Any] = {
    "required": True,
    "description": "which recorded sessions of a policy (proxy --record-rollouts) calibrate its alarm",
    "content": {"application/json": {"schema": {
        "type": "object", "required": ["policy"], "additionalProperties": False,
        "properties": {
            **{k: v for k, v in OPENAPI_REQUEST_BODY["content"]["application/json"]["schema"]["properties"].items()
               if k != "episodes"},
            "since": {"type": "number", "minimum": 0},
            "limit": {"type": "integer", "minimum": 1, "maximum": MAX_STORED_EPISODES}}}}},
}


def _policy_of(body: Any, known: frozenset[str], what: str) -> str:
    """The body's ``policy``, once the body is an object with known keys only (422 otherwise)."""
    if not isinstance(body, Mapping):
        raise JobError(422, "the body must be a JSON object")
    unknown = sorted(set(body) - known)
    if unknown:
        raise JobError(422, f"unknown keys {unknown}; known: {sorted(known)}")
    policy = _string(body, "policy")
    if policy is None:
        raise JobError(422, f"policy is required: {what}")
    return policy


def parse_sessions_request(body: Any) -> tuple[str, float, int, dict[str, Any]]:
    """(policy, since, limit, the rest of the calibrate-policy body) of a ``calibrate-policy/sessions`` body."""
    policy = _policy_of(body, SESSIONS_KEYS, "the upstream policy (its metadata's name) whose sessions to use")
    since, limit = body.get("since", 0), body.get("limit", 1000)
    if isinstance(since, bool) or not isinstance(since, (int, float)) or not since >= 0:
        raise JobError(422, f"since must be Unix seconds >= 0, got {since!r}")
    if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_STORED_EPISODES:
        raise JobError(422, f"limit must be an integer in [1, {MAX_STORED_EPISODES}], got {limit!r}")
    rest = {k: v for k, v in body.items() if k not in ("since", "limit")}
    return policy, float(since), limit, rest


def parse_policy_calibration(body: Any, state_key: str | None) -> dict[str, Any]:
    """Keyword arguments of ``calibrate_policy_alarm`` (plus ``episodes``, ``successes``, ``lengths``, ``dim``,
    ``observation_keys``) from the body; state_key: the contract's (fills a chunk's state from its observation)."""
    from safecontract.proxy.selection.ranking import recorded_chunks

    policy = _policy_of(body, POLICY_KEYS, "the name of the policy these rollouts are of")
    monitor = _string(body, "monitor", "dynamics_residual")
    beta = body.get("beta", 0.1)
    if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not 0 < beta < 1 or math.isnan(beta):
        raise JobError(422, f"beta must be a number in (0, 1), got {beta!r}")
    fallback = body.get("fallback", "all")
    if fallback not in ("all", "none"):
        raise JobError(422, f"fallback must be 'all' or 'none', got {fallback!r}")
    folds, seed = body.get("folds", 5), body.get("seed", 0)
    if isinstance(folds, bool) or not isinstance(folds, int) or not 2 <= folds <= 20:
        raise JobError(422, f"folds must be an integer in [2, 20], got {folds!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise JobError(422, f"seed must be an integer >= 0, got {seed!r}")
    episodes = body.get("episodes")
    if not isinstance(episodes, list) or len(episodes) < folds:
        raise JobError(422, f"episodes must be a list of at least {folds} rollouts (one per cross-fitting fold)")
    views_all, successes, lengths, keys_seen = [], [], [], None
    for i, ep in enumerate(episodes):
        if not isinstance(ep, Mapping):
            raise JobError(422, f"episodes[{i}] must be an object")
        bad = sorted(set(ep) - EPISODE_KEYS)
        if bad:
            raise JobError(422, f"episodes[{i}]: unknown keys {bad}")
        if not isinstance(ep.get("success"), bool):
            raise JobError(422, f"episodes[{i}].success must be true or false")
        if "chunks" not in ep:
            raise JobError(422, f"episodes[{i}].chunks is required (the raw chunks the proxy saw)")
        try:
            views, _ = recorded_chunks(i, {k: v for k, v in ep.items() if k not in ("success", "id", "seed", "steps")})
        except ValueError as exc:
            raise JobError(422, str(exc)) from None
        if state_key is not None and "states" not in ep:   # the robot's state: what the contract names
            views = [v._replace(state=v.observation.get(state_key)) if v.observation else v for v in views]
        for v in views:
            if v.observation:
                keys_seen = set(v.observation) if keys_seen is None else keys_seen & set(v.observation)
        views_all.append(views)
        successes.append(bool(ep["success"]))
        lengths.append(int(sum(v.executed.shape[0] for v in views)))
    dims = {v.raw.shape[1] for ep in views_all for v in ep}
    if len(dims) != 1:
        raise JobError(422, f"the episodes' chunks have different joint counts {sorted(dims)}")
    keys = body.get("observation_keys")
    if keys is None:
        keys = sorted(keys_seen or ())
    elif not isinstance(keys, list) or not all(isinstance(k, str) and k for k in keys):
        raise JobError(422, "observation_keys must be a list of keys")
    elif keys_seen is not None and not set(keys) <= keys_seen:
        raise JobError(422, f"observation_keys {sorted(set(keys) - keys_seen)} are not in every chunk's observation")
    return {"episodes": views_all, "successes": successes, "lengths": lengths, "dim": int(dims.pop()),
            "observation_keys": list(keys), "monitor": monitor, "beta": float(beta), "fallback": fallback,
            "policy": policy, "folds": folds, "seed": seed}


def calibrated_contract(contract: Mapping[str, Any], parsed: Mapping[str, Any]) -> tuple[dict[str, Any], dict]:
    """(the contract dict with ``metadata.monitor_params`` and ``metadata.policy_alarm``, the alarm's dict)."""
    from safecontract.proxy.alarm.policy_alarm import calibrate_policy_alarm, with_policy_alarm
    from safecontract.proxy.contract.model import Contract
    from safecontract.proxy.monitors.config import MonitorConfig

    c = Contract.from_dict(dict(contract))
    if parsed["dim"] != c.dim:
        raise JobError(422, f"the rollouts have {parsed['dim']} joints, the contract {c.dim}")
    config = MonitorConfig.from_dict(c.metadata["monitors"]) if "monitors" in c.metadata else MonitorConfig()
    try:
        alarm, params = calibrate_policy_alarm(
            parsed["episodes"], parsed["successes"], parsed["lengths"], config, parsed["dim"],
            parsed["observation_keys"], monitor=parsed["monitor"], beta=parsed["beta"], fallback=parsed["fallback"],
            policy=parsed["policy"], folds=parsed["folds"], seed=parsed["seed"])
    except ValueError as exc:
        raise JobError(422, f"policy calibration failed: {exc}") from None
    return with_policy_alarm(c, alarm, params).to_dict(), alarm.to_dict()


__all__ = ["OPENAPI_REQUEST_BODY", "SESSIONS_REQUEST_BODY", "calibrated_contract", "parse_policy_calibration",
           "parse_sessions_request"]
