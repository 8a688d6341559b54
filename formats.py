"""File formats shared by the CLI, the service and the simulators (I/O lives here, not in the guard core).

Demonstrations / episodes of actions are accepted as:
- `.npz`: every array is one episode of shape (T_i, D); episodes are taken in natural key order
  (`episode_2` before `episode_10`);
- `.json`: `{"episodes": [{"actions": [[...], ...]}, ...]}` (the REST calibrate body), or a bare list
  of such episode objects, or a bare list of (T_i, D) nested lists;
- a LeRobotDataset folder (any folder with `meta/info.json`; format v3.0 or v2.x, local): the frames of
  its `data/**/*.parquet` files split by `episode_index`, ordered by `frame_index`, actions from the
  `action` feature (D,). Read with pyarrow alone: no LeRobot, no torch, no network.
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
    if p.is_dir():
        if not is_lerobot_dataset(p):
            raise ValueError(f"{p}: a folder, but not a LeRobotDataset (no meta/info.json)")
        return load_lerobot_episodes(p, "action")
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
    raise ValueError(f"{p}: unsupported file type {p.suffix!r} (use .npz, .json or a LeRobotDataset folder)")


def save_episodes_npz(path: str | Path, episodes: list[np.ndarray]) -> Path:
    """Write episodes as `episode_0000`, ... arrays of a .npz file (the format calibration reads)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(p, **{f"episode_{i:04d}": np.asarray(e) for i, e in enumerate(episodes)})
    return p


# ------------------------------------------------------------------------------------ LeRobotDataset


def is_lerobot_dataset(path: str | Path) -> bool:
    """Whether ``path`` is a LeRobotDataset folder (it has ``meta/info.json``)."""
    return (Path(path) / "meta" / "info.json").is_file()


def lerobot_dataset_info(path: str | Path) -> dict[str, Any]:
    """The dataset's ``meta/info.json`` (fps, features, total_episodes, ...); ValueError if unreadable."""
    p = Path(path)
    try:
        info = json.loads((p / "meta" / "info.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a readable LeRobotDataset (meta/info.json: {exc})") from None
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise ValueError(f"{p}: meta/info.json has no 'features' mapping")
    return info


def lerobot_state_key(path: str | Path) -> str | None:
    """``"observation.state"`` when the dataset has it with the action's shape (it is then the robot's
    position in action units, where the proxy holds before any action was executed), else None."""
    feats = lerobot_dataset_info(path)["features"]
    state, action = feats.get("observation.state"), feats.get("action")
    if state is None or action is None:
        return None
    return "observation.state" if list(state.get("shape", [])) == list(action.get("shape", [None])) else None


def load_lerobot_episodes(path: str | Path, key: str = "action") -> list[np.ndarray]:
    """Per-episode (T_i, D) float64 arrays of the 1-D feature ``key`` of a LeRobotDataset folder.

    Episodes in ``episode_index`` order, frames in ``frame_index`` order. ValueError, naming the
    problem, for a missing feature, a feature that is not a vector, or missing/unreadable data files.
    """
    p = Path(path)
    feats = lerobot_dataset_info(p)["features"]
    if key not in feats:
        raise ValueError(f"{p}: the LeRobotDataset has no {key!r} feature (features: {', '.join(sorted(feats))})")
    shape = list(feats[key].get("shape") or [])
    if len(shape) != 1 or feats[key].get("dtype") in ("image", "video", "string"):
        raise ValueError(f"{p}: feature {key!r} must be a vector (D,), got dtype {feats[key].get('dtype')} "
                         f"shape {shape}")
    files = sorted((p / "data").rglob("*.parquet"))
    if not files:
        raise ValueError(f"{p}: the LeRobotDataset has no data files (data/**/*.parquet)")
    import pyarrow as pa
    import pyarrow.parquet as pq

    values, episode, frame = [], [], []
    for f in files:
        try:
            table = pq.read_table(f, columns=[key, "episode_index", "frame_index"])
        except (pa.ArrowException, OSError, KeyError) as exc:
            raise ValueError(f"{f}: cannot read {key!r}/episode_index/frame_index ({exc})") from None
        col = table.column(key).combine_chunks()
        if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
            flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
            if flat.size != len(col) * shape[0]:
                raise ValueError(f"{f}: {key!r} rows are not all of length {shape[0]}")
            values.append(flat.reshape(len(col), shape[0]))
        else:  # a (1,) feature may be stored as a plain number column
            values.append(np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, 1))
        episode.append(table.column("episode_index").to_numpy())
        frame.append(table.column("frame_index").to_numpy())
    arr, ep_idx, fr_idx = np.concatenate(values), np.concatenate(episode), np.concatenate(frame)
    if len(arr) == 0:
        raise ValueError(f"{p}: the LeRobotDataset holds no frames")
    if arr.shape[1] != shape[0]:
        raise ValueError(f"{p}: {key!r} has {arr.shape[1]} values per frame, info.json says {shape[0]}")
    order = np.lexsort((fr_idx, ep_idx))
    arr, ep_idx = arr[order], ep_idx[order]
    starts = np.flatnonzero(np.r_[True, ep_idx[1:] != ep_idx[:-1]])
    return [np.ascontiguousarray(a) for a in np.split(arr, starts[1:])]
