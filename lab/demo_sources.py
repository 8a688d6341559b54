"""Which failure sources `safecontract demo` runs: learned checkpoints when present, else synthetic profiles.

A *source* is one policy spec the demo runs episodes of; the demo ranks the monitors per source (the
paper's finding: different failure modes light up different monitors). ``resolve_sources`` picks, in
this order:

1. the specs the user named (``--profile``), labelled by what they are;
2. learned policies: every LeRobot checkpoint folder (``save_pretrained`` output: ``config.json``
   plus ``model.safetensors``) under ``checkpoint_root() / TASK``, when there are at least two;
   ``checkpoint_root()`` is ``$SAFECONTRACT_CHECKPOINTS``, else ``checkpoints/`` at the repository
   root (where trained checkpoints go);
3. otherwise the task's **synthetic fault profiles** (``TASK_PROFILES``): seeded transformations of
   the scripted expert's chunks (``sim_server/policies/faults.py``), chosen so that each source has
   both successes and failures and its own signature. None of them models a real policy architecture,
   and the demo says so.

The synthetic PushT defaults, measured with ``safecontract demo`` (seeds 0-19, clip mode, 50 cached
demos): noise 10/20 successes, signature ``jerk_violation_rate`` AUROC 0.98 [0.92, 1.00] (0.97 on the
first 50 steps alone); stall 11/20, signature ``stall_rate`` 0.82 [0.62, 0.98]. The noise's per-episode
``spread`` is what makes a per-step monitor predictive: with one sigma every episode has the same
jitter (``docs/results/pusht-stall-noise-50``, sigma 4: jerk_rms AUROC 0.49), and with a narrow spread
(sigma 20, spread 0.6, this demo's seeds) jerk_rms reached only 0.58 [0.31, 0.86].
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

#: Synthetic fault profiles per task: spec -> what it imitates (printed beside the spec).
TASK_PROFILES: dict[str, dict[str, str]] = {
    "pusht": {
        "pusht-expert+noise:sigma=24:spread=0.9": "jittery: Gaussian action noise, sigma 2-46 px varying per episode",
        "pusht-expert+stall:p=0.06": "stuck: random 25-step freezes, then a smooth catch-up",
    },
    # ALOHA: the profiles the demo had before (not tuned for a balanced mix of outcomes).
    "aloha-transfer-cube": {
        "aloha-expert": "the scripted expert, unchanged",
        "aloha-expert+noise:sigma=0.03": "jittery joint targets (0.03 rad noise)",
    },
    "aloha-insertion": {
        "aloha-expert": "the scripted expert, unchanged",
        "aloha-expert+noise:sigma=0.03": "jittery joint targets (0.03 rad noise)",
    },
}

SYNTHETIC = "synthetic"  # fault profiles of a scripted expert
LEARNED = "learned"  # LeRobot checkpoints found on disk
GIVEN = "given"  # named by the user


@dataclass(frozen=True)
class Sources:
    """The specs to run, what kind they are, and a short description of each (spec -> text)."""

    kind: str  # SYNTHETIC | LEARNED | GIVEN
    specs: tuple[str, ...]
    descriptions: dict[str, str]

    def headline(self) -> str:
        """One line saying what the sources are (the demo prints it first)."""
        if self.kind == LEARNED:
            return f"sources: {len(self.specs)} learned policies (LeRobot checkpoints found on disk)"
        if self.kind == SYNTHETIC:
            return ("sources: SYNTHETIC fault profiles of the scripted expert, not learned policies and not models "
                    "of real architectures (no learned checkpoints found)")
        return f"sources: {len(self.specs)} given on the command line"


def checkpoint_root() -> Path:
    """Where learned checkpoints are looked for: $SAFECONTRACT_CHECKPOINTS, else <repo>/checkpoints."""
    env = os.environ.get("SAFECONTRACT_CHECKPOINTS")
    if env:
        return Path(env).expanduser().resolve()  # the stack runs in its own folder
    return Path(__file__).resolve().parents[1] / "checkpoints"


def is_checkpoint(folder: Path) -> bool:
    """A LeRobot ``save_pretrained`` folder: config.json and model.safetensors."""
    return (folder / "config.json").is_file() and (folder / "model.safetensors").is_file()


def learned_checkpoints(task: str, root: Path | None = None) -> list[Path]:
    """Checkpoint folders under ROOT/TASK (one level deep), sorted by name."""
    base = (root or checkpoint_root()) / task
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and is_checkpoint(p))


def describe(spec: str) -> str:
    """What a user-given spec is: a fault profile, a checkpoint, a scripted policy or a server."""
    if spec.startswith(("ws://", "wss://")):
        return "your policy server"
    for profiles in TASK_PROFILES.values():
        if spec in profiles:
            return f"synthetic: {profiles[spec]}"
    if Path(spec).expanduser().is_dir():
        return "learned (LeRobot checkpoint)"
    return "synthetic fault profile" if "+" in spec else "scripted policy"


def resolve_sources(task: str, given: list[str] | None = None, *, root: Path | None = None) -> Sources:
    """The sources the demo runs (module docstring: given, else learned, else synthetic)."""
    if given:
        return Sources(GIVEN, tuple(given), {s: describe(s) for s in given})
    found = learned_checkpoints(task, root)
    if len(found) >= 2:
        return Sources(LEARNED, tuple(str(p) for p in found), {str(p): f"learned: {p.name}" for p in found})
    profiles = TASK_PROFILES.get(task, {})
    return Sources(SYNTHETIC, tuple(profiles), {s: f"synthetic: {d}" for s, d in profiles.items()})


__all__ = ["GIVEN", "LEARNED", "SYNTHETIC", "TASK_PROFILES", "Sources", "checkpoint_root", "describe",
           "is_checkpoint", "learned_checkpoints", "resolve_sources"]
