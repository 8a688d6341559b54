"""Training checkpoints: a servable ``save_pretrained`` folder plus the state to resume from.

Layout of ``OUT/checkpoints/<step, 6 digits>/``:

* what ``safecontract policy-server`` loads: ``config.json``, ``model.safetensors``,
  ``policy_preprocessor*.json`` / ``policy_postprocessor*`` (normalisation stats);
* ``training_state.pt``: step, optimizer, LR scheduler, sampler position (epoch, offset), the
  torch / numpy / python RNG states and the run's options. Only the newest ``keep_state``
  checkpoints keep it (the optimizer doubles the size); older ones stay servable.

A checkpoint is written to ``<step>.tmp`` and renamed, so a killed run never leaves a half folder
under its final name; ``OUT/final`` is a relative symlink to the newest one, replaced atomically.
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np

STATE_FILE = "training_state.pt"


def checkpoint_dir(out: Path, step: int) -> Path:
    """``out/checkpoints/<step:06d>``."""
    return out / "checkpoints" / f"{int(step):06d}"


def rng_state() -> dict[str, Any]:
    """The torch (CPU), numpy and python global generator states."""
    import torch

    # the legacy global numpy generator on purpose: it is what library code draws from implicitly
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),  # noqa: NPY002
            "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what ``rng_state`` returned."""
    import torch

    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    random.setstate(state["python"])


def save_checkpoint(out: Path, step: int, policy: Any, preprocessor: Any, postprocessor: Any,
                    training_state: dict[str, Any], *, keep_state: int = 2) -> Path:
    """Write checkpoint ``step`` (atomic rename), point ``out/final`` at it, prune old states."""
    import torch

    final = checkpoint_dir(out, step)
    tmp = final.with_name(final.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    policy.save_pretrained(tmp)
    preprocessor.save_pretrained(tmp)
    postprocessor.save_pretrained(tmp)
    torch.save(training_state, tmp / STATE_FILE)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link = out / "final"
    tmp_link = out / "final.tmp"
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    tmp_link.symlink_to(os.path.relpath(final, out))
    os.replace(tmp_link, link)
    for old in resumable_checkpoints(out)[:-keep_state] if keep_state > 0 else []:
        (old / STATE_FILE).unlink(missing_ok=True)
    return final


def resumable_checkpoints(out: Path) -> list[Path]:
    """Checkpoint folders under ``out/checkpoints`` holding a training state, oldest first."""
    root = out / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.isdigit() and (p / STATE_FILE).is_file()]
    return sorted(found, key=lambda p: int(p.name))


def load_training_state(folder: Path) -> dict[str, Any]:
    """The ``training_state.pt`` of a checkpoint folder (trusted: written by this module)."""
    import torch

    return torch.load(folder / STATE_FILE, map_location="cpu", weights_only=False)
