"""Batches from a state-only LeRobotDataset, gathered in memory with LeRobot's own semantics.

``LeRobotDataset.__getitem__`` costs ~5.5 ms per frame here (one HF-dataset query per key and
delta), i.e. ~350 ms per batch of 64: as long as a Diffusion step and several VQ-BeT steps on
this CPU. ``FrameBatches`` reads the dataset's numeric columns once into tensors and gathers a
batch with index arithmetic, reproducing ``DatasetReader.get_item`` for numeric features:
query index ``clamp(i + delta, ep_start, ep_end - 1)``, ``<key>_is_pad`` where ``i + delta`` lies
outside the episode (tests compare it with ``default_collate`` of ``__getitem__``). The delta
indices come from the dataset itself (``delta_timestamps`` * fps, LeRobot's rounding). Datasets
with video or image features are not handled here (``UnsupportedDataset``): use the DataLoader.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


class UnsupportedDataset(ValueError):
    """The dataset has features this fast path does not gather (images, videos, strings)."""


class FrameBatches:
    """``batch(indices)`` -> {key: (B, T, ...) or (B, ...) float tensor, key_is_pad: (B, T) bool}.

    dataset: a LeRobotDataset opened with the policy's ``delta_timestamps``.
    """

    def __init__(self, dataset: Any) -> None:
        import numpy as np
        import torch

        reader = dataset._ensure_reader()  # the reader holds the delta indices LeRobot computed
        if reader.hf_dataset is None:
            reader.load_and_activate()
        meta = dataset.meta
        if meta.video_keys or meta.camera_keys:
            raise UnsupportedDataset("dataset has camera features")
        if getattr(reader, "_absolute_to_relative_idx", None) is not None:
            raise UnsupportedDataset("episode-filtered dataset")
        self.delta_indices: dict[str, list[int]] = dict(reader.delta_indices or {})
        table = reader.hf_dataset.data  # the arrow table: flattening columns is ~1000x faster than rows
        if reader.hf_dataset._indices is not None:
            raise UnsupportedDataset("dataset rows are a selection")

        def column(key: str) -> Any:
            col = table.column(key).combine_chunks()
            shape = tuple(meta.features[key]["shape"])
            flat = col.flatten() if hasattr(col, "flatten") and shape not in ((), (1,)) else col
            return np.asarray(flat.to_numpy(zero_copy_only=False)).reshape(len(col), *shape)

        keys = [k for k, f in meta.features.items() if f["dtype"] in ("float32", "float64") and k != "timestamp"]
        self.columns = {k: torch.from_numpy(column(k).astype(np.float32)) for k in keys}
        index = np.asarray(table.column("index").to_numpy(), dtype=np.int64)
        if not np.array_equal(index, np.arange(len(index))):
            raise UnsupportedDataset("dataset rows are not its frames 0..N-1 in order")
        episode = torch.from_numpy(np.asarray(table.column("episode_index").to_numpy(), dtype=np.int64))
        eps = meta.episodes
        starts = torch.as_tensor(list(eps["dataset_from_index"]), dtype=torch.long)
        ends = torch.as_tensor(list(eps["dataset_to_index"]), dtype=torch.long)
        self.ep_start, self.ep_end = starts[episode], ends[episode]
        self.task = str(meta.tasks.index[0]) if len(meta.tasks) else ""

    def __len__(self) -> int:
        return int(self.ep_start.shape[0])

    def batch(self, indices: Sequence[int]) -> dict[str, Any]:
        """The collated batch for these frame indices (same keys/values as LeRobot's items)."""
        import torch

        idx = torch.as_tensor(list(indices), dtype=torch.long)
        lo, hi = self.ep_start[idx, None], self.ep_end[idx, None]
        out: dict[str, Any] = {}
        for key, col in self.columns.items():
            delta = self.delta_indices.get(key)
            if delta is None:
                out[key] = col[idx]
                continue
            q = idx[:, None] + torch.as_tensor(delta, dtype=torch.long)[None, :]
            out[key] = col[torch.maximum(lo, torch.minimum(hi - 1, q))]
            out[f"{key}_is_pad"] = (q < lo) | (q >= hi)
        out["index"] = idx
        out["task"] = [self.task] * len(idx)
        return out
