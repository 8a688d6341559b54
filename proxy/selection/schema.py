"""The request body of monitor selection (``POST /v1/monitors/select``): its JSON schema and its limits.

Plain Python on purpose: the REST layer publishes the schema at start-up, and importing the ranking
(``ranking.py``) would load scipy.stats into the service process for nothing.
"""

from __future__ import annotations

from typing import Any

__all__ = ["BODY_SCHEMA", "BOOTSTRAP_SCHEMES", "MAX_RESAMPLES"]

#: Resampling schemes of the AUROC bootstrap (``stats.bootstrap_auroc_ci``): within class, or pooled.
BOOTSTRAP_SCHEMES: tuple[str, ...] = ("stratified", "pooled")
MAX_RESAMPLES = 20_000   # bounds the work one request can ask for

_NUMBER: dict[str, Any] = {"type": "number"}
_ROWS: dict[str, Any] = {"type": "array", "minItems": 1, "items": {"type": "array", "minItems": 1, "items": _NUMBER}}
#: JSON schema of the body (the REST API's OpenAPI requestBody). ``ranking.select_monitors`` checks the rest
#: (equal row widths, K_i <= H_i, one entry per chunk, at least MIN_PER_CLASS episodes per class): ValueError.
BODY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["episodes"],
    "additionalProperties": False,
    "properties": {
        "episodes": {"type": "array", "minItems": 1, "items": {
            "type": "object",
            "required": ["success"],
            "additionalProperties": False,
            "properties": {
                "success": {"type": "boolean"},
                "actions": {**_ROWS, "description": "executed steps (T, D), env units"},
                "chunks": {"type": "array", "minItems": 1, "items": _ROWS,
                           "description": "raw chunks (H_i, D) in order; executed steps only unless `executed`"},
                "executed": {"type": "array", "items": {"type": "integer", "minimum": 1},
                             "description": "K_i, the executed leading steps of each chunk"},
                "states": {"type": "array", "items": {"anyOf": [
                    {"type": "array", "minItems": 1, "items": _NUMBER}, {"type": "null"}]},
                    "description": "observed state (S,) at each chunk's request, null where none"},
                "received_at": {"type": "array", "items": _NUMBER, "description": "arrival of each chunk, s"},
                "observations": {"type": "array", "items": {"anyOf": [
                    {"type": "object", "additionalProperties": {"type": "array", "items": _NUMBER}},
                    {"type": "null"}]},
                    "description": "the robot's observation values {key: (S,)} at each chunk's request, null "
                                   "where none (state vectors, for the fitted families)"},
                "samples": {"type": "array", "items": {"anyOf": [
                    {"type": "array", "minItems": 1, "items": {"anyOf": [_ROWS, {"type": "null"}]}},
                    {"type": "null"}]},
                    "description": "sample dispersion: per chunk the N samples of its observation (H_s, D), "
                                   "null where missing (the first: the robot's chunk); null for a chunk without"},
                "metrics": {"type": "object", "minProperties": 1,
                            "additionalProperties": {"anyOf": [_NUMBER, {"type": "null"}]}},
                "id": {}, "seed": {}, "steps": {},
            }}},
        "config": {"anyOf": [{"type": "object"}, {"type": "null"}],
                   "description": "MonitorConfig fields, or {\"task\": \"pusht\" | \"aloha\"}"},
        "bootstrap": {"anyOf": [{"type": "null"}, {"type": "object", "additionalProperties": False, "properties": {
            "resamples": {"type": "integer", "minimum": 100, "maximum": MAX_RESAMPLES},
            "seed": {"type": "integer", "minimum": 0},
            "scheme": {"type": "string", "enum": list(BOOTSTRAP_SCHEMES)}}}]},
        "alpha": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1},
    },
}
