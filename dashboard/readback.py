"""Reading a dashboard recording (.rrd) back with Rerun's own Python API (``rerun.chunk.RrdReader``).

For tests, reports and post-hoc checks: every temporal row of every entity, in step order, with
its ``step``/``chunk`` timeline values and its Scalars, TextLog or TextDocument payload; image rows
(camera frames: ``Image`` or JPEG ``EncodedImage``) are kept as their media type and byte size.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class EntityRows:
    """Temporal rows of one entity (sorted by step, stable)."""

    steps: list[int] = field(default_factory=list)
    chunks: list[int] = field(default_factory=list)
    scalars: list[list[float]] = field(default_factory=list)  # one list per row (Scalars entities)
    texts: list[str] = field(default_factory=list)  # TextLog and TextDocument entities
    levels: list[str] = field(default_factory=list)
    images: list[tuple[str, int]] = field(default_factory=list)  # (media type or "raw", bytes) per image row

    def __len__(self) -> int:
        return len(self.steps)

    def values(self) -> np.ndarray:
        """Scalars as an (N, width) float array (NaN for missing values)."""
        if not self.scalars:
            return np.empty((0, 0))
        return np.array([[np.nan if v is None else v for v in row] for row in self.scalars], dtype=np.float64)


def read_recording(path: str | Path) -> dict[str, EntityRows]:
    """Entity path -> its temporal rows. Static rows (styling) are skipped."""
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).store()
    out: dict[str, EntityRows] = {}
    for chunk in store.stream():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if "step" not in names:
            continue
        rows = out.setdefault(chunk.entity_path, EntityRows())
        steps = rb.column("step").to_pylist()
        chunks = rb.column("chunk").to_pylist() if "chunk" in names else [None] * len(steps)
        rows.steps += steps
        rows.chunks += chunks
        if "Scalars:scalars" in names:
            rows.scalars += [list(v) if v is not None else [] for v in rb.column("Scalars:scalars").to_pylist()]
        if "TextLog:text" in names:
            text = rb.column("TextLog:text").to_pylist()
            level = rb.column("TextLog:level").to_pylist() if "TextLog:level" in names else [None] * len(text)
            rows.texts += [t[0] if isinstance(t, list) else t for t in text]
            rows.levels += [lv[0] if isinstance(lv, list) and lv else lv for lv in level]
        if "TextDocument:text" in names:
            docs = rb.column("TextDocument:text").to_pylist()
            rows.texts += [d[0] if isinstance(d, list) else d for d in docs]
            rows.levels += ["DOCUMENT"] * len(docs)
        if "EncodedImage:blob" in names:
            media = (rb.column("EncodedImage:media_type").to_pylist() if "EncodedImage:media_type" in names
                     else [None] * len(steps))
            blobs = rb.column("EncodedImage:blob").to_pylist()
            rows.images += [(_first(m) or "encoded", len(_first(b) or b"")) for m, b in zip(media, blobs, strict=True)]
        if "Image:buffer" in names:
            rows.images += [("raw", len(_first(b) or b"")) for b in rb.column("Image:buffer").to_pylist()]
    for rows in out.values():
        order = sorted(range(len(rows.steps)), key=lambda i: rows.steps[i])
        rows.steps = [rows.steps[i] for i in order]
        rows.chunks = [rows.chunks[i] for i in order]
        if rows.scalars:
            rows.scalars = [rows.scalars[i] for i in order]
        if len(rows.texts) == len(order):
            rows.texts = [rows.texts[i] for i in order]
            rows.levels = [rows.levels[i] for i in order]
        if len(rows.images) == len(order):
            rows.images = [rows.images[i] for i in order]
    return out


def _first(v: object) -> object:
    """A component cell's single value (Rerun stores each cell as a list)."""
    return v[0] if isinstance(v, list) and v else v
