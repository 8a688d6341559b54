"""Demonstrations as a local LeRobotDataset (LeRobot 0.6.1, dataset format v3.0), written offline.

Interface
---------
``write_lerobot_dataset(root, episodes, *, task, fps=None, repo_id=None, cameras=False, use_videos=False,
records=None) -> Path`` writes with LeRobot's own API (``LeRobotDataset.create`` / ``add_frame`` /
``save_episode`` / ``finalize``), never the Hub (``HF_HUB_OFFLINE=1`` is set if unset).

* ``episodes``: one mapping per episode of per-step arrays, all with the same T >= 1:

  - ``"action"`` (T, D): executed actions in env units (PushT: absolute agent target, px; ALOHA: 14
    joint targets, rad / normalised gripper);
  - ``"observation.state"`` (T, S): PushT agent [x, y] px (S = 2); ALOHA qpos (S = 14);
  - ``"observation.environment_state"`` (T, E), when the task has one: PushT's 8 T-block keypoints
    [x0, y0, ..., x7, y7] px (E = 16, LeRobot's ``pusht_keypoints`` layout);
  - camera keys (``"observation.image"``, ``"observation.images.<cam>"``) (T, H, W, 3) uint8: written
    only with ``cameras=True`` (ignored otherwise), as PNG images in the parquet files, or mp4 videos
    with ``use_videos=True``.

  Frame t pairs the observation seen *before* step t with the action executed at step t (LeRobot's
  convention: a policy maps observation_t to action_t). These are exactly the wire observation keys
  the PushT / ALOHA clients send, so a policy trained on the dataset is served by ``policy-server``
  (sim_server/policies/lerobot_policy.py maps the same keys) and fed by the existing clients unchanged.
* Vectors are stored float32 (LeRobot's dtype, what its policies train on); every other key is an error.
* ``task``: the SafeContract task name (clients/tasks.TASKS); each frame's LeRobot ``task`` string is
  its description (``TASK_DESCRIPTIONS``), ``robot_type`` the task name, ``fps`` by default the task's
  control rate (``TASK_FPS``: PushT 10, ALOHA 50).
* ``repo_id``: a label only (default ``local/<root folder name>``); read back with
  ``LeRobotDataset(repo_id, root=root)``.
* ``root`` must not exist, be empty, or be a LeRobotDataset (then replaced). The dataset is written to
  a sibling temporary folder and renamed into place: an interrupted recording leaves no half dataset.
* ``records``: per-episode JSON-safe dicts (seed, success, steps, ...) written with the task name to
  ``meta/safecontract.json`` (LeRobot ignores it), so the data seed travels with the data.

``LeRobotDatasetWriter(root, task=..., ...)``: the same, one ``add_episode(mapping)`` at a time, then
``close(records)`` (what ``record_demos(..., out_format="lerobot")`` uses: frames never all in memory).

Reading without LeRobot or torch (what ``safecontract calibrate DIR`` does): ``formats.load_episodes``
/ ``formats.load_lerobot_episodes`` (pyarrow only).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.formats import is_lerobot_dataset

#: Control rate of each task (frames per second of its episodes).
TASK_FPS: dict[str, int] = {"pusht": 10, "aloha-transfer-cube": 50, "aloha-insertion": 50}
#: The language instruction stored as each frame's LeRobot ``task`` (LeRobot's own sim datasets' wording).
TASK_DESCRIPTIONS: dict[str, str] = {
    "pusht": "Push the T-shaped block onto the T-shaped target.",
    "aloha-transfer-cube": "Pick up the cube with the right arm and transfer it to the left arm.",
    "aloha-insertion": "Insert the peg into the socket.",
}
#: The vector keys a dataset may carry besides ``action`` (the state-only policies' inputs).
VECTOR_KEYS: tuple[str, ...] = ("observation.state", "observation.environment_state")
SIDECAR = "safecontract.json"


def is_camera_key(key: str) -> bool:
    """Whether ``key`` names a camera frame (LeRobot's image feature names)."""
    return key == "observation.image" or key.startswith("observation.images.")


def _vector_names(task: str, key: str, dim: int) -> list[str] | None:
    if task == "pusht" and key in ("action", "observation.state") and dim == 2:
        return ["x", "y"]
    if task == "pusht" and key == "observation.environment_state" and dim == 16:
        return [f"{axis}{i}" for i in range(8) for axis in ("x", "y")]
    if task.startswith("aloha") and key in ("action", "observation.state") and dim == 14:
        from safecontract.clients.robot_profile import ALOHA_JOINT_NAMES

        return list(ALOHA_JOINT_NAMES)
    return None


def checked_episode(ep: Mapping[str, Any], cameras: bool, index: int = 0) -> dict[str, np.ndarray]:
    """One episode as float32 vectors / uint8 frames, checked for known keys, shapes and one T >= 1."""
    if "action" not in ep:
        raise ValueError(f"episode {index} has no 'action'")
    arrays: dict[str, np.ndarray] = {}
    for key, value in ep.items():
        if is_camera_key(key):
            if not cameras:
                continue
            frames = np.asarray(value)
            if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
                raise ValueError(f"episode {index}: {key!r} must be (T, H, W, 3) uint8, "
                                 f"got {frames.shape} {frames.dtype}")
            arrays[key] = frames
        elif key == "action" or key in VECTOR_KEYS:
            vec = np.asarray(value, dtype=np.float32)
            if vec.ndim != 2:
                raise ValueError(f"episode {index}: {key!r} must be 2-D (T, dim), got shape {vec.shape}")
            if not np.all(np.isfinite(vec)):
                raise ValueError(f"episode {index}: {key!r} has non-finite values")
            arrays[key] = vec
        else:
            raise ValueError(f"episode {index}: unsupported key {key!r} (action, {', '.join(VECTOR_KEYS)}, cameras)")
    lengths = {k: len(a) for k, a in arrays.items()}
    if len(set(lengths.values())) != 1 or lengths["action"] < 1:
        raise ValueError(f"episode {index}: every key needs the same T >= 1, got {lengths}")
    if cameras and not any(is_camera_key(k) for k in arrays):
        raise ValueError(f"episode {index}: cameras=True but the episode carries no camera frames")
    return arrays


def dataset_features(task: str, first: Mapping[str, np.ndarray], *, use_videos: bool = False) -> dict[str, Any]:
    """LeRobot ``features`` for episodes shaped like ``first`` (a checked episode)."""
    feats: dict[str, Any] = {}
    for key, arr in first.items():
        if is_camera_key(key):
            feats[key] = {"dtype": "video" if use_videos else "image", "shape": tuple(int(s) for s in arr.shape[1:]),
                          "names": ["height", "width", "channels"]}
        else:
            dim = int(arr.shape[1])
            feats[key] = {"dtype": "float32", "shape": (dim,), "names": _vector_names(task, key, dim)}
    return feats


class LeRobotDatasetWriter:
    """Episode-by-episode writer (what ``write_lerobot_dataset`` and ``record_demos`` use).

    ``add_episode`` writes each episode as it comes, so a long recording with camera frames never
    holds them all in memory; ``close(records)`` finalizes and moves the dataset into ``root``;
    leaving a ``with`` block by an exception (or ``abort()``) discards it and leaves ``root`` as it was.
    Every episode must have the first one's keys and per-step shapes.
    """

    def __init__(self, root: str | os.PathLike[str], *, task: str, fps: int | None = None,
                 repo_id: str | None = None, cameras: bool = False, use_videos: bool = False) -> None:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a local dataset: never ask the Hub anything
        self.root = Path(root).expanduser().resolve()
        self.task, self.cameras, self.use_videos = task, bool(cameras), bool(use_videos)
        self.fps = int(fps if fps is not None else TASK_FPS.get(task, 0))
        if self.fps < 1:
            raise ValueError(f"fps must be >= 1 (no default for task {task!r})")
        if self.root.exists():
            if not self.root.is_dir():
                raise ValueError(f"{self.root} exists and is not a folder")
            if any(self.root.iterdir()) and not is_lerobot_dataset(self.root):
                raise ValueError(f"{self.root} is a non-empty folder that is not a LeRobotDataset; not overwriting it")
        try:
            from datasets.utils.logging import disable_progress_bar
            from lerobot.datasets.lerobot_dataset import LeRobotDataset
        except ImportError as exc:
            raise ValueError("writing a LeRobotDataset needs the lerobot extra (pip install "
                             f"'safecontract[lerobot]'): {exc}") from exc
        self._create, self._quiet = LeRobotDataset.create, disable_progress_bar
        self.repo_id = repo_id or f"local/{self.root.name}"
        self._tmp = self.root.parent / f".{self.root.name}.writing-{os.getpid()}"
        self._ds: Any = None
        self._shapes: dict[str, tuple[int, ...]] = {}
        self.episodes = 0

    def add_episode(self, episode: Mapping[str, Any]) -> None:
        """Check and write one episode (see the module docstring for its keys)."""
        arrays = checked_episode(episode, self.cameras, self.episodes)
        shapes = {k: a.shape[1:] for k, a in arrays.items()}
        if self._ds is None:
            self.root.parent.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._ds = self._create(self.repo_id, self.fps, root=self._tmp, robot_type=self.task,
                                    features=dataset_features(self.task, arrays, use_videos=self.use_videos),
                                    use_videos=self.use_videos)
            self._shapes = shapes
        elif shapes != self._shapes:
            raise ValueError(f"episode {self.episodes} has keys/shapes {shapes}, episode 0 has {self._shapes}")
        description = TASK_DESCRIPTIONS.get(self.task, self.task)
        for t in range(len(arrays["action"])):
            frame: dict[str, Any] = {k: a[t] for k, a in arrays.items()}
            frame["task"] = description
            self._ds.add_frame(frame)
        # LeRobot re-enables datasets' bars on its way (SuppressProgressBars): a "Map" bar per episode.
        self._quiet()
        self._ds.save_episode()
        self.episodes += 1

    def close(self, records: Sequence[Mapping[str, Any]] | None = None) -> Path:
        """Finalize; write ``meta/safecontract.json``; replace ``root`` by the new dataset. Returns ``root``."""
        if self._ds is None:
            raise ValueError("no episodes to write")
        try:
            self._ds.finalize()  # writes the parquet footers: without it the files are unreadable
            sidecar = {"task": self.task, "fps": self.fps,
                       "episodes": [dict(r) for r in records] if records is not None else None}
            (self._tmp / "meta" / SIDECAR).write_text(json.dumps(sidecar, indent=1))
            old = self.root.parent / f".{self.root.name}.old-{os.getpid()}"
            if self.root.exists():
                os.replace(self.root, old)
            os.replace(self._tmp, self.root)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            self.abort()
        return self.root

    def abort(self) -> None:
        """Discard what was written (``root`` is untouched)."""
        if self._ds is not None:
            self._ds.finalize()  # closes LeRobot's parquet writers before the folder goes
            self._ds = None
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> LeRobotDatasetWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.abort()  # after close() this only removes nothing; after an error it discards the dataset


def write_lerobot_dataset(root: str | os.PathLike[str], episodes: Sequence[Mapping[str, Any]], *, task: str,
                          fps: int | None = None, repo_id: str | None = None, cameras: bool = False,
                          use_videos: bool = False, records: Sequence[Mapping[str, Any]] | None = None) -> Path:
    """Write ``episodes`` as a LeRobotDataset at ``root`` (see the module docstring); returns ``root``."""
    if not episodes:
        raise ValueError("no episodes to write")
    checked = [checked_episode(ep, cameras, i) for i, ep in enumerate(episodes)]  # all checked before writing
    with LeRobotDatasetWriter(root, task=task, fps=fps, repo_id=repo_id, cameras=cameras,
                              use_videos=use_videos) as writer:
        for ep in checked:
            writer.add_episode(ep)
        return writer.close(records)
