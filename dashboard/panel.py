"""The per-session panel: the contract, the recommended monitors and the alarm state, as one document.

``/sessions/{sid}/panel`` is an ``rr.TextDocument`` (markdown) logged on the session's step timeline
whenever it changes (session start, an alarm, an outcome, the end), so scrubbing the timeline shows
the state at that moment. It says:

* the contract: name and version, mode, the enforced hard tier (bounds, velocity), the monitored soft
  tier, and the episode-calibrated alarm with its guarantee (``P(a nominal episode alarms) <= beta``,
  over how many held-out demonstration episodes);
* the recommended monitors: the contract's ``metadata.recommended_monitors`` when someone stored a
  ranking there, else a **live** ranking of this source's finished episodes: every ``outcome`` event
  labels the session's streaming monitor values at the episode's end, and once a source (the URL
  path the robot connected on) has ``MIN_PER_CLASS`` successes and failures, ``select_monitors`` ranks
  them (a small bootstrap: this runs on the sink's worker, in its child process by default);
* the alarm state: quiet (the detector's statistic against its threshold) or ALARM (how many, and at
  which step the last one fired), and the episode's outcomes so far.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from safecontract.dashboard.columns import num

LIVE_RESAMPLES = 300  # bootstrap resamples of the live ranking (small: it reruns as outcomes arrive)
RERANK_EVERY = 5
MIN_PER_CLASS = 5  # = proxy.selection.ranking.MIN_PER_CLASS (tests/test_dashboard.py checks): select refuses fewer


@dataclass
class LiveRanking:
    """Labelled episodes of one source and their ranking (``select_monitors`` response or None)."""

    episodes: list[dict[str, Any]] = field(default_factory=list)
    response: dict[str, Any] | None = None

    def add(self, success: bool, monitors: Mapping[str, Any]) -> None:
        metrics = {k: float(v) for k, v in monitors.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        if not metrics:
            return
        self.episodes.append({"success": bool(success), "metrics": metrics})
        ok = sum(e["success"] for e in self.episodes)
        # Re-rank when the source first qualifies, then every RERANK_EVERY episodes (each costs ~30 ms).
        due = self.response is None or len(self.episodes) % RERANK_EVERY == 0
        if due and ok >= MIN_PER_CLASS and len(self.episodes) - ok >= MIN_PER_CLASS:
            # Imported only now: proxy.selection.ranking pulls in scipy.stats (1-3 s), which most sinks never need.
            from safecontract.proxy.selection.ranking import select_monitors

            try:
                self.response = select_monitors({"episodes": self.episodes,
                                                 "bootstrap": {"resamples": LIVE_RESAMPLES, "seed": 0}})
            except ValueError:
                self.response = None

    def counts(self) -> tuple[int, int]:
        ok = sum(e["success"] for e in self.episodes)
        return ok, len(self.episodes) - ok


@dataclass
class SessionPanel:
    """What one session's panel shows (filled by the translator; ``markdown()`` renders it)."""

    sid: str
    source: str = "/"
    contract: str | None = None
    version: int | None = None
    mode: str | None = None
    contract_dict: dict[str, Any] | None = None
    statistic: float = math.nan
    threshold: float = math.nan
    alarms: int = 0
    last_alarm_step: int | None = None
    outcomes: list[bool] = field(default_factory=list)
    ended: str | None = None
    at: tuple[int, int, float] = (0, 0, 0.0)  # (step, chunk, wall) of the last change: where it is logged


def contract_summary(d: Mapping[str, Any]) -> dict[str, Any]:
    """The few fields of a contract's ``to_dict()`` the panel shows (the alarm's calibration arrays are
    large: they never travel to the sink's child process)."""
    alarm = d.get("alarm") if isinstance(d.get("alarm"), Mapping) else None
    meta = d.get("metadata") if isinstance(d.get("metadata"), Mapping) else {}
    soft = d.get("soft") if isinstance(d.get("soft"), Mapping) else None
    return {
        "lower": d.get("lower"), "upper": d.get("upper"), "joint_names": d.get("joint_names"),
        "max_delta": d.get("max_delta"),
        "soft": None if soft is None else {"alpha": soft.get("alpha", (meta.get("calibration") or {}).get("alpha"))},
        "alarm": None if alarm is None else {k: alarm.get(k) for k in ("kind", "threshold", "beta", "n_episodes",
                                                                        "guarantee")},
        "metadata": {"recommended_monitors": meta.get("recommended_monitors")},
    }


def _fmt(x: Any, nd: int = 3) -> str:
    v = num(x)
    return "–" if math.isnan(v) else f"{v:.{nd}g}"


def _contract_lines(p: SessionPanel) -> list[str]:
    if p.contract is None:
        return ["**Contract:** none (monitor-only: actions are not bounded or rate-limited)"]
    version = "" if p.version is None else f" v{p.version}"
    lines = [f"**Contract:** `{p.contract}`{version} · mode `{p.mode}`"]
    d = p.contract_dict or {}
    lower, upper, names = d.get("lower"), d.get("upper"), d.get("joint_names")
    if isinstance(lower, list) and isinstance(upper, list) and lower:
        if len(lower) <= 4:
            ok_names = isinstance(names, list) and len(names) == len(lower)
            labels = names if ok_names else [f"j{i}" for i in range(len(lower))]
            box = ", ".join(f"{n} ∈ [{_fmt(lo)}, {_fmt(hi)}]" for n, lo, hi in zip(labels, lower, upper, strict=True))
        else:
            box = f"{len(lower)} joints inside their ranges"
        vel = d.get("max_delta")
        v = f"; velocity ≤ {_fmt(max(num(x) for x in vel))}/step" if isinstance(vel, list) and vel else ""
        lines.append(f"- hard tier (enforced): {box}{v}")
    soft = d.get("soft")
    if isinstance(soft, dict):
        alpha = soft.get("alpha")
        lines.append("- soft tier (monitored, never changes an action): the conformal box"
                     + (f" at alpha = {alpha}" if alpha is not None else ""))
    alarm = d.get("alarm")
    if isinstance(alarm, dict):
        g = alarm.get("guarantee")
        lines.append(f"- alarm `{alarm.get('kind')}`: threshold {_fmt(alarm.get('threshold'), 4)}, "
                     f"P(a nominal episode alarms) ≤ {_fmt(g) if g is not None else alarm.get('beta')} "
                     f"(beta {alarm.get('beta')}, from {alarm.get('n_episodes')} held-out demo episodes)")
    return lines


def _recommended_lines(p: SessionPanel, live: LiveRanking | None) -> list[str]:
    stored = ((p.contract_dict or {}).get("metadata") or {}).get("recommended_monitors")
    if isinstance(stored, Mapping):
        stored = stored.get(p.source) or stored.get("*")
    if isinstance(stored, list) and stored:
        return [f"**Recommended monitors** (stored with the contract): {', '.join(map(str, stored))}"]
    if live is None:
        return ["**Recommended monitors:** no labelled episodes yet"]
    ok, failed = live.counts()
    resp = live.response
    if resp is None:
        return [(f"**Recommended monitors:** not ranked yet for this source: {ok} successful / {failed} failed "
                 "episodes (needs 5 of each)")]
    ranked = resp.get("ranking") or []
    primary = (resp.get("recommended") or {}).get("primary") or []
    top = ", ".join(f"{m} {resp['monitors'][m]['auroc']:.2f}" for m in ranked[:3])
    lines = [(f"**Recommended monitors** (live, this source's {ok} ok / {failed} failed episodes): "
              f"{', '.join(primary) if primary else 'none qualifies'}"), f"- best AUROC: {top}"]
    if any("LENGTH CONFOUND" in w for w in resp.get("warnings", [])):
        lines.append("- ⚠ length confound: episode length alone predicts failure as well")
    return lines


def markdown(p: SessionPanel, live: LiveRanking | None) -> str:
    """The panel's markdown (module docstring)."""
    lines = [f"### Session `{p.sid[:12]}` · source `{p.source}`"]
    lines += _contract_lines(p)
    lines += _recommended_lines(p, live)
    if p.alarms:
        where = f", the last at step {p.last_alarm_step}" if p.last_alarm_step is not None else ""
        stat = "" if math.isnan(p.statistic) else f"; statistic {_fmt(p.statistic, 4)} of {_fmt(p.threshold, 4)}"
        lines.append(f"**Alarm state: ALARM** ({p.alarms} alarm{'s' if p.alarms != 1 else ''}{where}{stat})")
    else:
        lines.append("**Alarm state:** quiet, no alarm"
                     + ("" if math.isnan(p.threshold) else f" (threshold {_fmt(p.threshold, 4)})"))
    if p.outcomes:
        ok = sum(p.outcomes)
        lines.append(f"**Episodes:** {ok} succeeded, {len(p.outcomes) - ok} failed")
    if p.ended:
        lines.append(f"**Session ended:** {p.ended}")
    return "\n\n".join(lines)


class PanelBook:
    """Every session's panel and every source's live ranking; which panels changed since the last flush."""

    def __init__(self) -> None:
        self.panels: dict[str, SessionPanel] = {}
        self.live: dict[str, LiveRanking] = {}
        self.dirty: set[str] = set()
        self._monitors: dict[str, Mapping[str, Any]] = {}

    def start(self, sid: str, payload: Mapping[str, Any], contract: Any, at: tuple[int, int, float]) -> None:
        """``session_start``: ``contract`` is the resolved Contract (or None)."""
        d = payload.get("contract_panel")  # added by isolation.with_bounds when the sink runs in a child
        if not isinstance(d, dict):
            d = contract_summary(contract.to_dict()) if contract is not None and hasattr(contract, "to_dict") else None
        self.panels[sid] = SessionPanel(sid, source=str(payload.get("path") or "/"), contract=payload.get("contract"),
                                        version=payload.get("contract_version"), mode=payload.get("mode"),
                                        contract_dict=d, at=at)
        self.dirty.add(sid)

    def _panel(self, sid: str, at: tuple[int, int, float] | None = None) -> SessionPanel:
        if sid not in self.panels:
            self.panels[sid] = SessionPanel(sid)
            self.dirty.add(sid)
        if at is not None:
            self.panels[sid].at = at
        return self.panels[sid]

    def chunk(self, sid: str, report: Mapping[str, Any]) -> None:
        """A chunk's report: the detector's state and the streaming monitors (kept for the outcome)."""
        p = self._panel(sid)
        det = report.get("detector") or {}
        p.statistic, p.threshold = num(det.get("statistic")), num(det.get("threshold"))
        if report.get("monitors"):
            self._monitors[sid] = report["monitors"]

    def alarm(self, sid: str, at: tuple[int, int, float]) -> None:
        p = self._panel(sid, at)
        p.alarms += 1
        p.last_alarm_step = int(at[0])
        self.dirty.add(sid)

    def outcome(self, sid: str, success: bool, at: tuple[int, int, float]) -> None:
        """Label the session's streaming monitors with the outcome; re-rank its source."""
        p = self._panel(sid, at)
        p.outcomes.append(bool(success))
        live = self.live.setdefault(p.source, LiveRanking())
        live.add(success, self._monitors.get(sid) or {})
        self.dirty.update(s for s, q in self.panels.items() if q.source == p.source)

    def end(self, sid: str, reason: str, at: tuple[int, int, float]) -> None:
        self._panel(sid, at).ended = reason
        self.dirty.add(sid)

    def take(self) -> list[tuple[str, tuple[int, int, float], str]]:
        """(sid, (step, chunk, wall), markdown) of every changed panel; ended sessions are then forgotten."""
        out = [(sid, self.panels[sid].at, markdown(self.panels[sid], self.live.get(self.panels[sid].source)))
               for sid in sorted(self.dirty) if sid in self.panels]
        self.dirty.clear()
        for sid in [s for s, q in self.panels.items() if q.ended]:
            del self.panels[sid]
            self._monitors.pop(sid, None)
        return out


def send_panels(rec: Any, book: PanelBook) -> None:
    """Log every changed panel as markdown at its (step, chunk, wall) (``rec``: the worker's RecordingStream)."""
    import rerun as rr

    from safecontract.dashboard import layout as L

    for sid, (step, chunk, wall), md in book.take():
        if rec is None:
            continue
        rec.set_time(L.TIMELINE_STEP, sequence=step)
        rec.set_time(L.TIMELINE_CHUNK, sequence=chunk)
        rec.set_time(L.TIMELINE_WALL, timestamp=wall)
        rec.log(L.Paths(sid).panel, rr.TextDocument(md, media_type=rr.MediaType.MARKDOWN))


__all__ = ["LIVE_RESAMPLES", "LiveRanking", "PanelBook", "SessionPanel", "contract_summary", "markdown",
           "send_panels"]
