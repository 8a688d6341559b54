"""The dashboard's Rerun blueprint, built in code and sent by the sink's worker thread.

One tab per session (newest active). Each tab, top to bottom:

- **Actions**: a grid with one time-series plot per joint (raw, enforced, lower and upper bound
  on the same axes);
- **Monitors** (a grid, one small plot per streaming monitor) beside **Detector** (conformal p-values;
  CUSUM statistic with its threshold plus alarm markers) and **Events** (violation markers by joint
  index; episode / hold / fault / alarm lanes);
- **Log**: the TextLog (lifecycle, violations, holds, faults, alarms).

A **Robot** column (what the robot sees: its camera frames, and its state vector under them) is added
when the session's observations carried them; the **Session** panel (contract, recommended monitors,
alarm state; ``panel.py``) sits beside the log.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import rerun.blueprint as rrb

from safecontract.dashboard.layout import Paths


@dataclass
class SessionView:
    """What the blueprint needs to know about one session."""

    session_id: str
    title: str
    action_labels: list[str] = field(default_factory=list)
    monitor_names: list[str] = field(default_factory=list)
    has_camera: bool = False
    has_state: bool = False


def _grid(views: list[rrb.View], name: str) -> rrb.Grid:
    cols = max(1, min(4, math.ceil(math.sqrt(len(views))))) if views else 1
    return rrb.Grid(*views, grid_columns=cols, name=name)


def session_tab(view: SessionView) -> rrb.Container:
    """The layout of one session's tab."""
    p = Paths(view.session_id)
    actions = [
        rrb.TimeSeriesView(origin=p.action(label), contents="$origin", name=label) for label in view.action_labels
    ] or [rrb.TimeSeriesView(origin=f"{p.root}/actions", name="actions")]
    monitors = [
        rrb.TimeSeriesView(origin=p.monitor(name), contents="$origin", name=name,
                           plot_legend=rrb.PlotLegend(visible=False))
        for name in view.monitor_names
    ] or [rrb.TimeSeriesView(origin=f"{p.root}/monitors", name="monitors")]
    detector = rrb.Vertical(
        rrb.TimeSeriesView(origin=p.p_value, contents="$origin", name="conformal p-value"),
        rrb.TimeSeriesView(
            origin=f"{p.root}/detector", contents=[p.cusum, p.alarm_marker], name="CUSUM statistic / threshold"
        ),
        rrb.TimeSeriesView(
            origin=p.root,
            contents=[f"{p.root}/violations/**", f"{p.root}/events/**"],
            name="violations (joint index) / events",
        ),
        name="Detector",
    )
    middle: list[rrb.Container | rrb.View] = [_grid(monitors, "Monitors"), detector]
    robot: list[rrb.View] = []
    if view.has_camera:
        robot.append(rrb.Spatial2DView(origin=p.camera, name="camera (what the robot sees)"))
    if view.has_state:
        robot.append(rrb.TimeSeriesView(origin=p.state, contents="$origin", name="robot state"))
    if robot:
        middle.append(rrb.Vertical(*robot, row_shares=[3, 1][: len(robot)], name="Robot"))
    bottom = rrb.Horizontal(
        rrb.TextDocumentView(origin=p.panel, contents="$origin", name="Session: contract, monitors, alarm"),
        rrb.TextLogView(origin=p.log, contents="$origin", name="Log"),
        column_shares=[1, 2],
    )
    return rrb.Vertical(
        _grid(actions, "Actions: raw / enforced / bounds"),
        rrb.Horizontal(*middle, column_shares=[2, 1.4] + ([1.2] if robot else [])),
        bottom,
        row_shares=[3, 3, 1.8],
        name=view.title,
    )


def build_blueprint(sessions: Sequence[SessionView]) -> rrb.Blueprint:
    """The whole dashboard: one tab per session, the newest one active; a log-only tab when empty."""
    if not sessions:
        root: rrb.Container | rrb.View = rrb.TextLogView(origin="/sessions", name="SafeContract: waiting for sessions")
    else:
        tabs = [session_tab(v) for v in sessions]
        root = rrb.Tabs(*tabs, active_tab=len(tabs) - 1, name="Sessions")
    return rrb.Blueprint(
        root,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # The session-global step is the natural x axis; "following" keeps a live view at the newest data.
        rrb.TimePanel(state="collapsed", timeline="step", play_state="following"),
        auto_views=False,
    )


#: At most one blueprint per interval (s): building and sending one costs ~80 ms of CPU (8 tabs), and
#: sending one per view change (each session's start, monitors, camera) cost ~12 s of a 40-episode demo.
BLUEPRINT_INTERVAL_S = 2.0


class BlueprintSender:
    """Sends the blueprint when the set of views changed, at most every ``interval_s`` unless forced."""

    def __init__(self, interval_s: float = BLUEPRINT_INTERVAL_S) -> None:
        self.interval_s = interval_s
        self._sig: tuple[Any, ...] | None = None
        self._at = -math.inf
        self.sent = 0

    def maybe_send(self, rec: Any, views: Sequence[SessionView], *, force: bool = False) -> bool:
        """Send (``rec``: the worker's RecordingStream) if the views changed and it is time; True if sent."""
        sig = tuple((v.session_id, tuple(v.action_labels), tuple(v.monitor_names), v.has_camera, v.has_state)
                    for v in views)
        now = time.monotonic()
        if rec is None or sig == self._sig or (not force and now - self._at < self.interval_s):
            return False
        self._sig, self._at = sig, now
        rec.send_blueprint(build_blueprint(list(views)), make_active=True, make_default=True)
        self.sent += 1
        return True
