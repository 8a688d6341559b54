"""CalibrationReport: what a calibration did, for both tiers and the alarm, and how held-out demos fare.

Kept apart from ``calibrate.py`` (the procedure) because the service, the CLI and the experiment read
and print reports without calibrating.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["CalibrationReport"]


@dataclass
class CalibrationReport:
    """What a calibration did and how well it covers held-out episodes.

    Soft tier (monitored): ``lower`` / ``upper`` / ``max_delta`` / ``soft_max_accel`` are the
    α-conformal box and the percentile rate limits. Coverages are fractions in [0, 1] on the holdout
    episodes, ``None`` when there is no holdout: ``coverage_all`` frames with every joint inside the
    soft box, ``coverage_per_joint`` per joint; ``velocity_coverage_*`` within-episode deltas within
    the soft velocity limit; ``coverage_4sigma_all`` the same for the μ ± 4σ box, for comparison;
    ``width_ratio_vs_4sigma`` per joint (upper - lower) / (8σ) of the final soft bounds.

    Hard tier (enforced): ``hard_*``; ``hard_from_envelope`` lists the joints whose hard bounds are
    the given envelope (the others come from the demonstrations' range widened by ``hard_margin``).

    ``touches``: cross-fitted (each episode against limits fitted without it), for ``"hard"`` and
    ``"soft"``: ``{"frames", "episodes"}`` = fraction of held-out frames / episodes that break any
    limit of the tier, ``"by_kind"`` = fraction of frames per kind (bounds, velocity, acceleration),
    ``"n_frames"``, ``"n_episodes"``. Demonstrations should essentially never touch the hard tier;
    they touch the soft tier by construction (about α of the frames).

    ``alarm``: the episode-calibrated alarm (see ``safecontract.proxy.alarm.episode_alarm``): kind, beta,
    threshold, rank, n_episodes, guarantee, enough, loo_rate, folds, maxima. Joints are 0-based.
    """

    n_episodes: int
    n_cal_episodes: int
    n_holdout_episodes: int
    n_fit_episodes: int
    n_rank_episodes: int
    n_frames: int
    n_cal_frames: int
    n_fit_frames: int
    n_rank_frames: int
    n_holdout_frames: int
    alpha: float
    q_hat: float | None                  # None if infinite (envelope used)
    q_rank: int                          # k of the order statistic (1-based), may exceed n_rank_frames
    coverage_all: float | None
    coverage_per_joint: list[float] | None
    velocity_coverage_per_joint: list[float] | None
    velocity_coverage_all: float | None
    coverage_4sigma_all: float | None
    width_ratio_vs_4sigma: list[float]
    envelope_clipped_joints: list[int]
    constant_joints: list[int]
    velocity_percentile: float
    seed: int
    cal_fraction: float
    fit_fraction: float
    joint_names: list[str] | None = None
    lower: list[float] = field(default_factory=list)
    upper: list[float] = field(default_factory=list)
    max_delta: list[float] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    holdout_episodes: list[int] = field(default_factory=list)  # indices into the input episodes
    # Filled by `safecontract.proxy.guard.calibrate_contract`: the guard's alarm replayed on the
    # holdout episodes, {"episodes", "alarmed", "rate"}.
    detector_holdout: dict[str, Any] | None = None
    beta: float = 0.05
    state_key: str | None = None
    soft_max_accel: list[float] | None = None
    hard_lower: list[float] = field(default_factory=list)
    hard_upper: list[float] = field(default_factory=list)
    hard_max_delta: list[float] = field(default_factory=list)
    hard_max_accel: list[float] | None = None
    hard_margin: float = 1.5
    hard_from_envelope: list[int] = field(default_factory=list)
    touches: dict[str, Any] = field(default_factory=dict)
    alarm: dict[str, Any] | None = None

    def to_dict(self) -> dict:
        """JSON-safe dict (builtins only)."""
        d = asdict(self)
        if d["q_hat"] is not None and not math.isfinite(d["q_hat"]):
            d["q_hat"] = None
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CalibrationReport:
        """Inverse of :meth:`to_dict`; unknown keys are rejected."""
        names = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown CalibrationReport keys {unknown}")
        try:
            return cls(**dict(d))
        except TypeError as exc:
            raise ValueError(f"malformed CalibrationReport: {exc}") from None

    # ------------------------------------------------------------------ text
    def format_table(self) -> str:
        """Readable plain-text summary: both tiers per joint, held-out touches, the alarm's guarantee."""

        def pct(x: float | None) -> str:
            return "   n/a" if x is None else f"{100.0 * x:6.2f}"

        q = "inf (envelope)" if self.q_hat is None else f"{self.q_hat:.4f}"
        lines = [
            (f"episodes: {self.n_episodes} ({self.n_cal_episodes} calibration = {self.n_fit_episodes} fit + "
             f"{self.n_rank_episodes} rank, {self.n_holdout_episodes} holdout; seed {self.seed})"),
            (f"frames:   {self.n_frames} ({self.n_fit_frames} fit, {self.n_rank_frames} rank, "
             f"{self.n_holdout_frames} holdout)"),
            (f"soft tier (monitored, never changes an action): alpha {self.alpha:g}: q_hat = {q} "
             f"(order statistic {self.q_rank} of {self.n_rank_frames}); velocity p{self.velocity_percentile:g}"),
            (f"  holdout coverage, all joints: bounds {pct(self.coverage_all)} %   4-sigma box "
             f"{pct(self.coverage_4sigma_all)} %   velocity {pct(self.velocity_coverage_all)} %"),
            (f"hard tier (enforced): bounds = envelope at joints {self.hard_from_envelope or 'none'}, else demo range "
             f"x {self.hard_margin:g}; velocity / acceleration = {self.hard_margin:g} x the largest per-episode peak"),
            "",
            (f"{'joint':>12} {'hard lower':>11} {'hard upper':>11} {'soft lower':>11} {'soft upper':>11} "
             f"{'hard vel':>9} {'soft vel':>9} {'cov %':>7} {'vcov %':>7}  notes"),
        ]
        for j in range(len(self.lower)):
            name = self.joint_names[j] if self.joint_names else str(j)
            notes = []
            if j in self.envelope_clipped_joints:
                notes.append("envelope")
            if j in self.constant_joints:
                notes.append("constant")
            cov = None if self.coverage_per_joint is None else self.coverage_per_joint[j]
            vcov = None if self.velocity_coverage_per_joint is None else self.velocity_coverage_per_joint[j]
            hl = self.hard_lower[j] if self.hard_lower else math.nan
            hu = self.hard_upper[j] if self.hard_upper else math.nan
            hv = self.hard_max_delta[j] if self.hard_max_delta else math.nan
            lines.append(
                f"{name[:12]:>12} {hl:11.5g} {hu:11.5g} {self.lower[j]:11.5g} {self.upper[j]:11.5g} "
                f"{hv:9.4g} {self.max_delta[j]:9.4g} {pct(cov):>7} {pct(vcov):>7}  {','.join(notes)}"
            )
        lines.append("")
        for tier in ("hard", "soft"):
            t = self.touches.get(tier)
            if t:
                kinds = ", ".join(f"{k} {pct(v).strip()} %" for k, v in t.get("by_kind", {}).items())
                lines.append(f"held-out demos touching the {tier} tier (cross-fitted): {pct(t['frames']).strip()} % of "
                             f"{t['n_frames']} frames, {pct(t['episodes']).strip()} % of {t['n_episodes']} episodes"
                             f" ({kinds})")
        lines.extend(self._alarm_lines())
        if self.detector_holdout:
            dh = self.detector_holdout
            lines.append(f"alarm replayed on the {dh['episodes']} holdout demos through the guard: {dh['alarmed']} "
                         f"alarmed ({100 * dh['rate']:.0f} %)")
        for w in self.warnings:
            lines.append(f"warning: {w}")
        return "\n".join(lines)

    def _alarm_lines(self) -> list[str]:
        a = self.alarm
        if not a:
            return []
        thr = "none" if a.get("threshold") is None else f"{a['threshold']:.4g}"
        lines = [(f"alarm ({a['kind']}): threshold {thr} = order statistic {a['rank']} of the maxima over "
                  f"{a['n_episodes']} held-out demo episodes (cross-fitted, {a.get('folds')} folds)")]
        if a.get("enough"):
            lines.append(f"  guarantee: P(a new nominal episode alarms) <= {100 * a['guarantee']:.1f} % "
                         f"(beta {100 * a['beta']:g} %), for episodes exchangeable with the demonstrations")
        else:
            need = max(1, math.ceil(1.0 / a["beta"] - 1e-9) - 1)
            lines.append(f"  TOO FEW EPISODES for beta {100 * a['beta']:g} %: the guarantee needs >= {need} episodes, "
                         f"got {a['n_episodes']}; the threshold is the largest maximum, which only bounds the "
                         f"rate by {100 * a['guarantee']:.1f} % (record more demonstrations)")
        if a.get("loo_rate") is not None:
            lines.append(f"  measured (leave-one-out over the held-out maxima): {100 * a['loo_rate']:.1f} % of "
                         "episodes alarm")
        return lines
