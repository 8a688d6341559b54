"""The experiment's configuration: what to run, its validation, names, and the folder's config file.

``ExperimentConfig`` is what ``safecontract experiment`` runs; ``identity()`` is the part that decides
the results and is checked when an existing folder is resumed (``prepare_folder``). Conditions are
the proxy modes (``proxy/enforcement/modes.py``, the one home of the mode names): ``none`` is the proxy in
``monitor`` mode, every other mode is its own condition.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from safecontract.clients.tasks import TASKS as task_registry
from safecontract.lab.demos import DEFAULT_DEMOS, EXPERTS
from safecontract.proxy.enforcement.modes import mode_names

# condition name -> proxy mode: "none" is the proxy in monitor mode; every other mode is its own condition.
CONDITIONS: dict[str, str] = {"none": "monitor", **{m: m for m in mode_names() if m != "monitor"}}
TASKS: tuple[str, ...] = tuple(task_registry)
CONTRACT_NAME = "experiment"
CONFIG_FILE = "experiment.json"
RESULTS_FILE = "results.json"
TABLE_FILE = "table.md"
#: Demo seeds start here (+ S): disjoint from the evaluation seeds S .. S+N-1, so the contract is never
#: calibrated on the very initial states it is evaluated on.
DEMO_SEED_OFFSET = 1_000_000
DEFAULT_PREFIXES: tuple[int, ...] = (25, 50, 100)
#: Config keys that decide the results: they must match when an existing folder is resumed.
IDENTITY_KEYS = ("task", "policies", "episodes", "seed", "conditions", "demos", "exec_steps", "task_kwargs",
                 "resamples", "alpha", "beta", "prefixes", "shifts", "detection", "calibration_episodes", "samples")
#: What an identity key reads as in a folder written before the key existed.
IDENTITY_DEFAULTS: dict[str, Any] = {"shifts": [], "detection": False, "calibration_episodes": None, "samples": 1}
#: Seeds of the detection study's calibration rollouts start here (+ S): disjoint from the demos' and from the
#: test seeds S .. S+N-1 that every world shares (a shifted episode that starts like a calibration episode would
#: hide its shift for its first steps).
CALIBRATION_SEED_OFFSET = 2_000_000
#: The run folder (under each policy's) of the detection study's calibration rollouts.
CALIBRATION_CELL = "calibration"
#: The condition (proxy) every shifted world runs through: monitor mode, so the world's own failures and
#: the alarms on them are measured without enforcement changing the outcome.
SHIFT_CONDITION = "none"
#: Significance level of the monitor selection's Holm-corrected tests (not the contract's conformal alpha).
SELECTION_ALPHA = 0.05


class ExperimentError(ValueError):
    """The experiment cannot run as asked (bad configuration, mismatching resume, wrong policy served)."""


@dataclass
class ExperimentConfig:
    """What to run. ``policies``: policy-server specs or ws:// URLs of running policy servers."""

    task: str
    policies: list[str]
    episodes: int
    out: str
    seed: int = 0
    conditions: list[str] = field(default_factory=lambda: ["none", "clip"])
    demos: int = DEFAULT_DEMOS  # lab/demos.py says why
    exec_steps: int | None = None
    workers: int = 1
    ray: str | None = None  # Ray address ("auto", "local", "ray://..." or host:port); None = local processes
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    resamples: int = 2000
    alpha: float = 0.05  # soft tier: the alpha-conformal box (monitored, never enforced)
    beta: float = 0.05  # alarm budget: P(a nominal episode alarms) <= beta
    nominal: bool = True  # add the task's expert alone as the first policy (the nominal row)
    prefixes: list[int] = field(default_factory=lambda: list(DEFAULT_PREFIXES))
    layout: str = "auto"  # "shared" | "per-policy" | "auto" (see _plan_groups)
    per_condition_selection: bool = False
    progress: bool = True
    rerun: bool = True  # each condition's proxy records DIR/recordings/<condition>-group<n>.rrd
    # Shifted worlds (clients/shifts.py canonical texts, e.g. "block_scale=1.4"): each runs every policy
    # through the SHIFT_CONDITION proxy, beside the in-distribution conditions. PushT only.
    shifts: list[str] = field(default_factory=list)
    # The detection study (lab/experiment/detection.py): calibration rollouts in distribution on seeds of their
    # own (S + CALIBRATION_SEED_OFFSET + i, i < calibration_episodes or episodes), the none runs and every shifted
    # world as the test rollouts.
    detection: bool = False
    calibration_episodes: int | None = None
    # Sample dispersion (proxy/service/samples.py): every proxy asks the policy for N samples per observation
    # (``safecontract proxy --samples N``); the rollouts record them, the sample_dispersion family scores them.
    samples: int = 1

    @property
    def n_calibration(self) -> int:
        """Calibration rollouts per policy of the detection study (0 without it)."""
        if not self.detection:
            return 0
        return self.episodes if self.calibration_episodes is None else self.calibration_episodes

    @property
    def calibration_seed(self) -> int:
        return self.seed + CALIBRATION_SEED_OFFSET

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ExperimentError(f"unknown task {self.task!r}; choose one of {', '.join(TASKS)}")
        if not self.policies:
            raise ExperimentError("give at least one --policy")
        if len(set(self.policies)) != len(self.policies):
            raise ExperimentError("the same --policy is given twice")
        if self.episodes < 1:
            raise ExperimentError(f"--episodes must be >= 1, got {self.episodes}")
        if self.seed < 0:
            raise ExperimentError(f"--seed must be >= 0, got {self.seed}")
        unknown = [c for c in self.conditions if c not in CONDITIONS]
        if unknown:
            raise ExperimentError(f"unknown condition(s) {unknown}; choose from {', '.join(CONDITIONS)}")
        if "none" not in self.conditions:
            raise ExperimentError("--conditions must include 'none' (the monitor-only reference condition)")
        if len(set(self.conditions)) != len(self.conditions):
            raise ExperimentError("a condition is given twice")
        if self.demos < 2:
            raise ExperimentError(f"--demos must be >= 2 (calibration needs a holdout), got {self.demos}")
        if self.exec_steps is not None and self.exec_steps < 1:
            raise ExperimentError(f"--exec-steps must be >= 1, got {self.exec_steps}")
        if self.workers < 1:
            raise ExperimentError(f"--workers must be >= 1, got {self.workers}")
        if not 100 <= self.resamples <= 20_000:
            raise ExperimentError(f"--resamples must be in [100, 20000], got {self.resamples}")
        if not 0 < self.alpha < 1:
            raise ExperimentError(f"--alpha must be in (0, 1), got {self.alpha}")
        if not 0 < self.beta < 1:
            raise ExperimentError(f"--beta must be in (0, 1), got {self.beta}")
        if any(k < 4 for k in self.prefixes):
            raise ExperimentError(f"prefix lengths must be >= 4 steps, got {self.prefixes}")
        if self.layout not in ("auto", "shared", "per-policy"):
            raise ExperimentError(f"layout must be auto, shared or per-policy, got {self.layout!r}")
        if self.calibration_episodes is not None and not self.detection:
            raise ExperimentError("--calibration-episodes needs --detection")
        from safecontract.proxy.monitors.sample_dispersion import MAX_SAMPLES

        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or not 1 <= self.samples <= MAX_SAMPLES:
            raise ExperimentError(f"--samples must be an integer in 1..{MAX_SAMPLES}, got {self.samples!r}")
        if self.calibration_episodes is not None and self.calibration_episodes < 2:
            raise ExperimentError(f"--calibration-episodes must be >= 2, got {self.calibration_episodes}")
        self.shift_worlds()

    def shift_worlds(self) -> list[Any]:
        """The parsed shifts (``clients.shifts.Shift``), checked: PushT only, no world twice, canonical
        text, and the task's expert among the policies (its success in each world is the difficulty)."""
        from safecontract.clients.shifts import parse_shifts

        try:
            worlds = parse_shifts(self.shifts, self.task)
        except ValueError as exc:
            raise ExperimentError(str(exc)) from None
        odd = [f"{s!r} (write {str(w)!r})" for s, w in zip(self.shifts, worlds, strict=True) if s != str(w)]
        if odd:
            raise ExperimentError(f"shifts must be in their canonical form: {', '.join(odd)}")
        expert = EXPERTS.get(self.task)
        if worlds and expert not in self.policies:
            raise ExperimentError(f"shifted worlds need the task's expert ({expert}) among the policies: its "
                                  "success in each world says how hard the shift is. Drop --no-nominal or add "
                                  f"--policy {expert}")
        return worlds

    def with_nominal(self) -> ExperimentConfig:
        """This config with the task's expert as the first policy (when ``nominal`` and not given)."""
        expert = EXPERTS.get(self.task)
        if not self.nominal or expert is None or expert in self.policies:
            return self
        return replace(self, policies=[expert, *self.policies])

    def identity(self) -> dict[str, Any]:
        """The keys that decide the results (checked on resume), JSON-safe."""
        d = asdict(self)
        return json.loads(json.dumps({k: d[k] for k in IDENTITY_KEYS}))


def is_url(spec: str) -> bool:
    """A ws:// or wss:// URL of a running policy server (not a spec the experiment serves itself)."""
    return spec.startswith(("ws://", "wss://"))


def policy_label(spec: str) -> str:
    """How a policy is shown in tables and figures. Fault profiles are labelled as what they are."""
    if is_url(spec):
        return f"{spec} (external policy server)"
    from safecontract.sim_server.policies import POLICY_REGISTRY, split_policy_spec

    base, faults = split_policy_spec(spec)
    if faults:
        return f"{spec} (synthetic fault profile)"
    if base in POLICY_REGISTRY:
        return f"{spec} (scripted)"
    if os.path.isdir(os.path.expanduser(base)):
        return f"{Path(base).name} (LeRobot checkpoint)"
    return spec


def policy_slugs(specs: Sequence[str]) -> dict[str, str]:
    """spec -> a folder name that is safe on every file system, unique within the experiment."""
    out: dict[str, str] = {}
    used: set[str] = set()
    for spec in specs:
        s = re.sub(r"[^A-Za-z0-9._+=-]+", "_", spec).strip("._") or "policy"
        s = s[:100]
        slug, n = s, 2
        while slug in used or slug in {"stack", "demos"}:
            slug, n = f"{s}-{n}", n + 1
        used.add(slug)
        out[spec] = slug
    return out


def prepare_folder(cfg: ExperimentConfig, out: Path) -> dict[str, str]:
    """Create/check DIR/experiment.json; returns the spec -> folder map."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / CONFIG_FILE
    ident = cfg.identity()
    if path.exists():
        try:
            prev = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ExperimentError(f"{path} is not valid JSON ({exc}); use another --out folder") from None
        prev_ident = prev.get("config", {})
        diff = [k for k in IDENTITY_KEYS if prev_ident.get(k, IDENTITY_DEFAULTS.get(k)) != ident.get(k)]
        if diff:
            details = "; ".join(f"{k}: folder has {prev_ident.get(k)!r}, asked {ident.get(k)!r}" for k in diff)
            raise ExperimentError(f"{out} holds an experiment with another configuration ({details}). "
                                  "Resume with the same options or use another --out folder.")
        return dict(prev["folders"])
    folders = policy_slugs(cfg.policies)
    from safecontract._version import __version__

    body = {"config": ident, "folders": folders, "labels": {s: policy_label(s) for s in cfg.policies},
            "contract_name": CONTRACT_NAME, "demo_seed": cfg.seed + DEMO_SEED_OFFSET, "version": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    write_json(path, body)
    return folders


def write_json(path: Path, body: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=2) + "\n")
    os.replace(tmp, path)
