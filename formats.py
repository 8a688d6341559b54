"""File formats shared by the CLI, the service and the simulators (I/O lives here, not in the guard core).

Demonstrations / episodes of actions are accepted as:
- `.npz`: every array is one episode of shape (T_i, D); episodes are taken in natural key order
  (`episode_2` before `episode_10`);
- `.json`: `{"episodes": [{"actions": [[...], ...]}, ...]}` (the REST calibrate body), or a bare list
  of such episode objects, or a bare list of (T_i, D) nested lists.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np


def _natural_key(s: str) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def episodes_from_obj(obj: Any) -> list[np.ndarray]:
    """Episodes from a decoded JSON (or msgpack) object; raises ValueError with the reason."""
    if isinstance(obj, dict):
        if "episodes" not in obj:
            raise ValueError("expected an object with an 'episodes' list")
        obj = obj["episodes"]
    if not isinstance(obj, list) or not obj:
        raise ValueError("'episodes' must be a non-empty list")
    out: list[np.ndarray] = []
    for i, ep in enumerate(obj):
        if isinstance(ep, dict):
            if "actions" not in ep:
                raise ValueError(f"episode {i} has no 'actions'")
            ep = ep["actions"]
        try:
            arr = np.asarray(ep, dtype=np.float64)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"episode {i}: actions must be a (T, D) array of numbers ({exc})") from None
        if arr.ndim != 2:
            raise ValueError(f"episode {i}: actions must be 2-D (T, D); got shape {arr.shape}")
        out.append(arr)
    return out


def load_episodes(path: str | Path) -> list[np.ndarray]:
    """Load demonstration episodes from a .npz or .json file (see module docstring)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such file")
    if p.suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:
            keys = sorted(z.files, key=_natural_key)
            if not keys:
                raise ValueError(f"{p}: the archive holds no arrays")
            eps = [np.asarray(z[k], dtype=np.float64) for k in keys]
        for k, a in zip(keys, eps, strict=True):
            if a.ndim != 2:
                raise ValueError(f"{p}: array {k!r} must be 2-D (T, D); got shape {a.shape}")
        return eps
    if p.suffix == ".json":
        try:
            obj = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{p}: not valid JSON ({exc})") from None
        return episodes_from_obj(obj)
    raise ValueError(f"{p}: unsupported file type {p.suffix!r} (use .npz or .json)")


def save_episodes_npz(path: str | Path, episodes: list[np.ndarray]) -> Path:
    """Write episodes as `episode_0000`, ... arrays of a .npz file (the format calibration reads)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(p, **{f"episode_{i:04d}": np.asarray(e) for i, e in enumerate(episodes)})
    return p
