"""The guard's alarm statistics: the episode-calibrated CUSUM and the two per-frame ones kept for comparison.

Every guard runs all three on the raw executed steps; ``DetectorConfig.kind`` (default: the
contract's calibrated alarm, else the computed-ARL LLR CUSUM, as schema v1 contracts had) picks the
one whose alarms the guard raises. The others' state is reported next to it.

``episode_cusum``        soft-tier evidence CUSUM, threshold from held-out demonstration episodes
                         (``safecontract.proxy.alarm.episode_alarm``): P(nominal episode alarms) <= β.
``bernoulli_llr_cusum``  LLR CUSUM on x_t = 1[p_t < α], threshold from a computed in-control ARL
                         (``detect.BernoulliCUSUM``): exact for i.i.d. frames, not for episodes.
``paper_cusum``          the founding paper's CUSUM on the same exceedances (``detect.PaperCUSUM``).
``policy_monitor``       a monitor's value against its threshold calibrated on the policy's own rollouts
                         (``safecontract.proxy.alarm.policy_alarm``; ``contract.metadata["policy_alarm"]``):
                         the default whenever the contract carries one.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from safecontract.proxy.alarm.cusum import BernoulliCUSUM, PaperCUSUM
from safecontract.proxy.alarm.episode_alarm import EpisodeAlarm, EvidenceModel
from safecontract.proxy.alarm.policy_alarm import KIND as POLICY_KIND
from safecontract.proxy.alarm.policy_alarm import METADATA_KEY as POLICY_KEY
from safecontract.proxy.alarm.policy_alarm import PolicyAlarm, PolicyMonitorAlarm
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.contract.tiers import ALARM_KINDS
from safecontract.proxy.reports import json_float

__all__ = ["DETECTOR_KINDS", "DetectorConfig", "GuardDetectors"]

#: What ``DetectorConfig.kind`` may name: a contract's alarm kinds and the policy alarm.
DETECTOR_KINDS: tuple[str, ...] = (*ALARM_KINDS, POLICY_KIND)


@dataclass
class DetectorConfig:
    """Which statistic raises the guard's alarms, and the per-frame detectors' parameters.

    ``kind``: one of ``DETECTOR_KINDS``, or None = the contract's policy alarm when it has one, else its
    calibrated alarm when it has one (``episode_cusum``), else ``bernoulli_llr_cusum``. ``alpha``: exceedance
    level of the per-frame detectors (x_t = 1[p_t < alpha]); the LLR CUSUM tests rate p0 = alpha against ``p1`` with a
    threshold whose computed in-control ARL is ``target_arl0`` steps; ``paper_k`` (default alpha)
    and ``paper_h`` are the paper CUSUM's drift and threshold.
    """

    alpha: float = 0.05
    p1: float = 0.25
    target_arl0: float = 10_000.0
    paper_k: float | None = None
    paper_h: float = 3.0
    kind: str | None = None

    def __post_init__(self) -> None:
        if self.kind is not None and self.kind not in DETECTOR_KINDS:
            raise ValueError(f"unknown detector kind {self.kind!r}; choose one of {', '.join(DETECTOR_KINDS)}")


class GuardDetectors:
    """The three statistics of one session (not thread-safe: one per guard)."""

    def __init__(self, contract: Contract | None, config: DetectorConfig) -> None:
        self.config = config
        self.episode: EpisodeAlarm | None = None
        alarm = contract.alarm if contract is not None else None
        if alarm is not None and alarm.kind == "episode_cusum" and alarm.params:
            scorer = contract.soft.scorer if contract.soft is not None else None  # type: ignore[union-attr]
            model = EvidenceModel.from_params(alarm.params, scorer, hard=contract)
            self.episode = EpisodeAlarm(model, alarm.threshold)
        stored = contract.metadata.get(POLICY_KEY) if contract is not None else None
        self.policy: PolicyMonitorAlarm | None = (PolicyMonitorAlarm(PolicyAlarm.from_dict(stored))
                                                  if stored is not None else None)
        kind = config.kind or (POLICY_KIND if self.policy is not None
                               else alarm.kind if alarm is not None else "bernoulli_llr_cusum")
        if kind == "episode_cusum" and self.episode is None:
            raise ValueError("detector kind 'episode_cusum' needs a contract with a calibrated alarm "
                             "(recalibrate it from demonstrations)")
        if kind == POLICY_KIND and self.policy is None:
            raise ValueError("detector kind 'policy_monitor' needs a contract with a policy alarm "
                             "(safecontract calibrate-policy, or POST /v1/contracts/NAME/calibrate-policy)")
        self.kind = kind
        self.llr = _llr_cusum(config.alpha, config.p1, config.target_arl0)
        k = config.paper_k
        self.paper = PaperCUSUM(k=config.alpha if k is None else k, h=config.paper_h)
        self._arl0 = json_float(_llr_arl0(config.alpha, config.p1, config.target_arl0))  # of the llr built here
        self._state: dict[str, Any] | None = None

    def reset(self) -> None:
        self._state = None
        self.llr.reset()
        self.paper.reset()
        if self.episode is not None:
            self.episode.reset()
        if self.policy is not None:
            self.policy.reset()

    def update(self, raw_executed: np.ndarray, p_values: np.ndarray | None) -> bool:
        """Feed the raw executed steps (K, D) and their p-values (None without a scorer); True if
        the selected statistic alarmed."""
        self._state = None
        fired = {"episode_cusum": False, "bernoulli_llr_cusum": False, "paper_cusum": False}
        if self.episode is not None:
            fired["episode_cusum"] = self.episode.update(raw_executed)
        if p_values is not None:
            exceed = p_values < self.config.alpha
            fired["bernoulli_llr_cusum"] = bool(self.llr.update(exceed))
            fired["paper_cusum"] = bool(self.paper.update(exceed))
        return fired.get(self.kind, False)

    def update_policy(self, monitors: dict[str, float]) -> bool:
        """Feed the monitors' values after a chunk to the policy alarm; True if it fired and raises the
        guard's alarms (``kind`` is ``policy_monitor``). No-op (False) without a policy alarm."""
        if self.policy is None:
            return False
        self._state = None
        fired = self.policy.update(monitors)
        return fired and self.kind == POLICY_KIND

    def changed(self) -> None:
        """The statistics were updated from outside ``update`` (the compiled observe step)."""
        self._state = None

    def state(self) -> dict[str, Any]:
        """JSON-safe: the selected statistic's ``kind/statistic/threshold/n_alarms`` at the top (what the
        dashboard plots), every statistic under its own name, and the LLR CUSUM's computed ARL₀.

        Built once per update (every report between two updates shows the same state): a fresh
        top-level dict each call, whose nested dicts are shared, so treat it as read-only."""
        if self._state is None:
            self._state = self._build_state()
        return dict(self._state)

    def _build_state(self) -> dict[str, Any]:
        llr = {"statistic": json_float(self.llr.statistic), "threshold": json_float(self.llr.threshold),
               "n_alarms": int(self.llr.n_alarms)}
        paper = {"statistic": json_float(self.paper.statistic), "threshold": json_float(self.paper.threshold),
                 "n_alarms": int(self.paper.n_alarms)}
        per_kind: dict[str, dict[str, Any]] = {"bernoulli_llr_cusum": llr, "paper_cusum": paper}
        if self.episode is not None:
            e = self.episode
            per_kind["episode_cusum"] = {"statistic": json_float(e.statistic), "threshold": json_float(e.threshold),
                                         "n_alarms": int(e.n_alarms), "maximum": json_float(e.maximum)}
        if self.policy is not None:
            per_kind[POLICY_KIND] = self.policy.state()
        sel = per_kind[self.kind]
        return {"kind": self.kind, "statistic": sel["statistic"], "threshold": sel["threshold"],
                "n_alarms": sel["n_alarms"], "statistics": per_kind, "arl0": self._arl0,
                "paper_cusum": paper["statistic"], "paper_alarms": paper["n_alarms"]}


@functools.lru_cache(maxsize=32)
def _llr_alarm_units(p0: float, p1: float, target_arl0: float) -> int:
    # The threshold search solves a Markov chain per candidate: do it once per configuration.
    return int(BernoulliCUSUM.for_arl(p0, p1, target_arl0).lattice["alarm_units"])


@functools.lru_cache(maxsize=32)
def _llr_arl0(p0: float, p1: float, target_arl0: float) -> float:
    """The computed in-control ARL (steps) of the detector `_llr_cusum` builds."""
    return float(_llr_cusum(p0, p1, target_arl0).arl0)


def _llr_cusum(p0: float, p1: float, target_arl0: float) -> BernoulliCUSUM:
    """A fresh LLR CUSUM whose computed in-control ARL is >= target_arl0 steps."""
    return BernoulliCUSUM(p0, p1, _llr_alarm_units(float(p0), float(p1), float(target_arl0)))
