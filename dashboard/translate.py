"""Event translation: the proxy's EventBus events -> rows of the Rerun entity tree (``layout.py``).

``EventTranslator.handle(event)`` maps one event (``session_start``, ``chunk``, ``violation``, ``hold``,
``fault``, ``alarm``, ``reset``, ``outcome``, ``session_end``; payloads documented in
``proxy/service/events.py``) onto a session's entities, buffering rows in a ``ColumnWriter`` (the
robot's observation, camera frames and state: ``observation.py``; the session panel: ``panel.py``);
``send_pending()`` sends the batch and ``maybe_send_blueprint()`` updates the viewer's tabs. It keeps
the per-session step/chunk mapping across episode resets. It runs on the sink's worker only: in the
sink's child process by default (``isolation.py``), never on the relay's event loop.

Contract bounds, in this order: ``session_start``/``chunk`` payload key ``contract_bounds``
(``{"lower", "upper", "joint_names"}``), ``contract_resolver(name, version)``, the fallback
``contract`` (never for monitor-only sessions); without any, the bound series are NaN.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from safecontract.dashboard import layout as L
from safecontract.dashboard.columns import ColumnWriter, SessionState, finite_or_nan, num, raw_array
from safecontract.dashboard.observation import ObservationDecoder, log_observation
from safecontract.dashboard.panel import PanelBook, send_panels
from safecontract.proxy.service.events import Event

if TYPE_CHECKING:
    from safecontract.dashboard.blueprint import SessionView
    from safecontract.proxy.contract.model import Contract

log = logging.getLogger("safecontract.dashboard")

#: Tabs kept in the blueprint (the newest sessions).
MAX_BLUEPRINT_TABS = 8

_LEVEL_INFO, _LEVEL_WARN, _LEVEL_ERROR = "INFO", "WARN", "ERROR"
_COLORS = {"raw": (150, 150, 150), "enforced": (31, 119, 180), "lower": (214, 39, 40), "upper": (214, 39, 40)}
_LANE_COLORS = {"episode": (44, 160, 44), "hold": (255, 127, 14), "fault": (214, 39, 40), "alarm": (148, 103, 189)}
_KIND_COLORS = [(214, 39, 40), (255, 127, 14), (188, 189, 34), (227, 119, 194), (140, 86, 75), (23, 190, 207),
                (127, 127, 127)]
_KINDS = ("bounds", "velocity", "acceleration", "jerk", "non_finite", "shape", "dtype")


class EventTranslator:
    """Turns events into buffered rows of ``writer`` (module docstring). Not thread-safe: one worker.

    max_active_sessions: sessions shown at once; events of further sessions are skipped and counted
    (``sessions_skipped``).
    """

    def __init__(
        self,
        writer: ColumnWriter,
        *,
        contract: Contract | None = None,
        contract_resolver: Callable[[str | None, int | None], Contract | None] | None = None,
        joint_names: Sequence[str] | None = None,
        max_active_sessions: int = 64,
    ) -> None:
        self.writer = writer
        self.contract = contract
        self.contract_resolver = contract_resolver
        self.joint_names = list(joint_names) if joint_names is not None else None
        self.max_active_sessions = max_active_sessions
        self.sessions_skipped = 0
        self._sessions: dict[str, SessionState] = {}
        self._skipped: OrderedDict[str, None] = OrderedDict()
        self._views: OrderedDict[str, SessionView] = OrderedDict()
        self._blueprint: Any = None  # blueprint.BlueprintSender, made on first use (imports rerun.blueprint)
        self._ended: list[SessionState] = []
        self.panels = PanelBook()  # panel.py: contract, recommended monitors, alarm state per session
        self.observations = ObservationDecoder()  # observation.py: the robot's camera frames and state

    def send_pending(self) -> None:
        """Send everything buffered: each session's chunk columns, then the per-entity rows."""
        rows = self.writer.take_rows()
        if self.writer.rec is None:
            return
        for st in list(self._sessions.values()) + self._ended:
            self.writer.send_chunks(st)
        self._ended = []
        self.writer.send_rows(rows)
        send_panels(self.writer.rec, self.panels)

    def _text(self, st: SessionState, step: int, chunk: int, wall: float, level: str, text: str) -> None:
        self.writer.text(st.paths.log, step, chunk, wall, level, text)

    # ------------------------------------------------------------------ sessions
    def _session(self, ev: Event) -> SessionState | None:
        st = self._sessions.get(ev.session_id)
        if st is not None:
            return st
        if ev.session_id in self._skipped:
            return None
        if len(self._sessions) >= self.max_active_sessions:
            self.sessions_skipped += 1
            self._skipped[ev.session_id] = None
            while len(self._skipped) > 4096:
                self._skipped.popitem(last=False)
            log.warning("Rerun sink: %d sessions already shown; not logging session %s", len(self._sessions),
                        ev.session_id)
            return None
        st = SessionState(ev.session_id, L.Paths(ev.session_id))
        self._sessions[ev.session_id] = st
        return st

    def _resolve_bounds(self, st: SessionState, dim: int) -> None:
        """Joint names and bounds of a session whose action dimension just became known."""
        lower = upper = None
        names: list[str] | None = None
        src = st.bounds_payload
        if src:
            lower, upper = src.get("lower"), src.get("upper")
            names = src.get("joint_names")
        if lower is None and not st.monitor_only:
            contract = None
            if self.contract_resolver is not None and st.contract is not None:
                contract = self.contract_resolver(st.contract, st.contract_version)
            if contract is None:
                contract = self.contract
            if contract is not None:
                lower, upper = contract.lower, contract.upper
                names = names or (list(contract.joint_names) if contract.joint_names else None)
        names = names or self.joint_names
        st.names = list(names) if names is not None and len(names) == dim else L.default_joint_names(dim)

        def vec(x: Any) -> np.ndarray:
            if x is None:
                return np.full(dim, np.nan)
            a = np.asarray([num(v) for v in np.ravel(np.asarray(x, dtype=object))], dtype=np.float64)
            return a if a.shape == (dim,) else np.full(dim, np.nan)

        st.lower, st.upper = vec(lower), vec(upper)
        st.dim = dim
        st.groups = L.joint_groups(dim)
        st.labels = [L.group_label(g, st.names) for g in st.groups]
        if len(set(st.labels)) != len(st.labels):  # duplicate joint names: fall back to indices
            st.names = L.default_joint_names(dim)
            st.labels = [L.group_label(g, st.names) for g in st.groups]
        import rerun as rr

        for group, label in zip(st.groups, st.labels, strict=True):
            series = [f"{st.names[j]} {s}" if len(group) > 1 else s for j in group for s in L.ACTION_SERIES]
            colors = [_COLORS[s] for _ in group for s in L.ACTION_SERIES]
            widths = [1.0, 2.0, 1.0, 1.0] * len(group)
            self.writer.style(st.paths.action(label),
                              lambda s=series, c=colors, w=widths: rr.SeriesLines(names=s, colors=c, widths=w))

    # ------------------------------------------------------------------ event handlers
    def handle(self, ev: Event) -> None:
        """Translate one event (its rows go out with the next ``send_pending``)."""
        st = self._session(ev)
        if st is None:
            return
        handler = getattr(self, f"_on_{ev.kind}", None)
        if handler is not None:
            handler(st, ev, ev.payload)
        if ev.kind == "session_end":
            self._ended.append(self._sessions.pop(ev.session_id))  # its buffered rows go out with this batch

    def _lane(self, st: SessionState, lane: str, step: int, chunk: int, wall: float) -> None:
        import rerun as rr

        entity = st.paths.event(lane)
        self.writer.style(entity, lambda: rr.SeriesPoints(names=[lane], colors=[_LANE_COLORS[lane]],
                                                          markers=["diamond"], marker_sizes=[5.0]))
        self.writer.add(entity, step, chunk, wall, np.array([L.EVENT_LANES[lane]]))

    def _on_session_start(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        st.contract = p.get("contract")
        st.contract_version = p.get("contract_version")
        st.monitor_only = bool(p.get("monitor_only"))
        st.mode = p.get("mode")
        if isinstance(p.get("contract_bounds"), dict):
            st.bounds_payload = p["contract_bounds"]
        step, chunk = st.cursor()
        contract = f"{st.contract} v{st.contract_version}" if st.contract else "none (monitor-only)"
        self._text(
            st, step, chunk, ev.time, _LEVEL_INFO,
            f"session {st.sid} start: contract={contract} mode={st.mode} exec_steps={p.get('exec_steps')} "
            f"upstream={p.get('upstream')} peer={p.get('peer')}",
        )
        if st.monitor_only:
            self._text(st, step, chunk, ev.time, _LEVEL_WARN, "monitor-only: actions are NOT bounded or rate-limited")
        self._lane(st, "episode", step, chunk, ev.time)
        resolved = (self.contract_resolver(st.contract, st.contract_version)
                    if self.contract_resolver is not None and st.contract is not None else None)
        self.panels.start(st.sid, p, None if st.monitor_only or not st.contract else resolved or self.contract,
                          (step, chunk, ev.time))

    def _on_chunk(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        rep: dict[str, Any] = p.get("report") or {}
        enforced = np.asarray(p["enforced"], dtype=np.float64)
        if enforced.ndim != 2 or enforced.shape[1] < 1:
            raise ValueError(f"chunk event with enforced actions of shape {enforced.shape}, expected (H, D)")
        horizon, dim = enforced.shape
        if st.bounds_payload is None and isinstance(p.get("contract_bounds"), dict):
            st.bounds_payload = p["contract_bounds"]
            st.dim = None
        if st.dim != dim:
            if st.buf.ks:
                self.writer.send_chunks(st)  # rows of the old width must not be stacked with the new
            self._resolve_bounds(st, dim)
        idx = int(rep.get("chunk", p.get("chunk", 0)))
        if st.last_chunk is not None and idx <= st.last_chunk:
            # The guard restarted its chunk counter without a `reset` event: an in-band episode start.
            st.new_episode(None)
            self._text(st, st.next_step, st.last_g_chunk + 1, ev.time, _LEVEL_INFO,
                       f"episode {st.episode} start (in-band reset)")
            self._lane(st, "episode", st.next_step, st.last_g_chunk + 1, ev.time)
        k = int(rep.get("executed_steps") or horizon)
        k = max(0, min(k, horizon))
        g_chunk = st.chunk_base + idx
        g_start = st.step_base + int(rep.get("step_start", st.next_step - st.step_base))
        st.last_chunk, st.last_g_chunk, st.last_g_start, st.last_k = idx, g_chunk, g_start, k
        st.next_step = max(st.next_step, g_start + k)
        last_step = g_start + max(k - 1, 0)
        wall = ev.time

        b = st.buf
        b.steps.append(g_start + np.arange(k, dtype=np.int64))
        b.ks.append(k)
        b.chunk_ids.append(g_chunk)
        b.walls.append(wall)
        b.last_steps.append(last_step)
        b.enforced.append(finite_or_nan(enforced[:k]))
        b.raw.append(raw_array(p.get("raw"), enforced.shape)[:k])
        monitors = rep.get("monitors") or {}
        for name in monitors:
            if name not in st.monitors and len(st.monitors) < L.MAX_MONITOR_ENTITIES:
                st.monitors.append(name)
        b.monitors.append(monitors)
        det = rep.get("detector") or {}
        b.cusum.append((num(det.get("statistic")), num(det.get("threshold"))))
        timing = p.get("proxy_timing") or {}
        b.timing.append(tuple(num(timing.get(name)) for name in L.TIMING_SERIES))  # type: ignore[arg-type]
        p_values = rep.get("p_values") or []
        if p_values:
            n = min(len(p_values), max(k, 1))
            b.pv_steps.append(g_start + np.arange(n, dtype=np.int64))
            b.pv_chunks.append(np.full(n, g_chunk, dtype=np.int64))
            b.pv_walls.append(np.full(n, wall))
            b.pv_values.append(np.array(p_values[:n], dtype=np.float64))  # None -> nan

        image = p.get("image")
        if isinstance(image, np.ndarray) and image.ndim in (2, 3) and wall - st.last_image_wall >= 1.0 / L.IMAGE_MAX_HZ:
            st.last_image_wall = wall
            st.has_camera = True
            rec = self.writer.rec
            assert rec is not None
            rec.set_time(L.TIMELINE_STEP, sequence=last_step)
            rec.set_time(L.TIMELINE_CHUNK, sequence=g_chunk)
            rec.set_time(L.TIMELINE_WALL, timestamp=wall)
            rec.log(st.paths.camera, rr.Image(image))

        self.panels.chunk(st.sid, rep)
        if p.get("observation") is not None:  # what the robot saw at the chunk's first step ({codec, bytes})
            log_observation(self.writer, self.observations, st, p["observation"], g_start, g_chunk, wall)
        self._update_view(st)

    def _on_violation(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        listed = p.get("violations") or []
        for v in listed:
            kind = str(v.get("kind", "unknown"))
            joint = int(v.get("joint", -1))
            step = st.step_base + int(v.get("step", st.next_step - st.step_base))
            chunk = st.chunk_base + int(v.get("chunk", p.get("chunk", 0)))
            entity = st.paths.violation(kind)
            color = _KIND_COLORS[_KINDS.index(kind)] if kind in _KINDS else (127, 127, 127)
            self.writer.style(entity, lambda kind=kind, color=color: rr.SeriesPoints(
                names=[kind], colors=[color], markers=["cross"], marker_sizes=[4.0]))
            self.writer.add(entity, step, chunk, ev.time, np.array([float(joint)]))
            name = st.names[joint] if 0 <= joint < len(st.names) else ("all" if joint < 0 else str(joint))
            index = int(v.get("index", 0))
            # The guard checks all H raw steps; only the first K reach the robot.
            proposed = " (proposed, not executed)" if index >= st.last_k else ""
            self._text(
                st, step, chunk, ev.time, _LEVEL_WARN,
                f"violation {kind}: joint {name} ({joint}) value={num(v.get('value')):.6g} "
                f"limit={num(v.get('limit')):.6g} magnitude={num(v.get('magnitude')):.3g} "
                f"(chunk {v.get('chunk')}, step {v.get('step')}, episode {st.episode}){proposed}",
            )
        total = int(p.get("total", len(listed)))
        if total > len(listed):
            step, chunk = st.step_base + int(p.get("step_start", 0)), st.chunk_base + int(p.get("chunk", 0))
            counts = ", ".join(f"{k}={n}" for k, n in sorted((p.get("counts") or {}).items()))
            self._text(st, step, chunk, ev.time, _LEVEL_WARN,
                       f"{total - len(listed)} more violations in chunk {p.get('chunk')} not listed ({counts})")

    def _chunk_pos(self, st: SessionState, chunk: Any) -> tuple[int, int]:
        """(step, chunk) of the guard's chunk index ``chunk`` if it is the last one seen, else the cursor."""
        if chunk is not None and st.last_chunk is not None and int(chunk) == st.last_chunk:
            return st.last_g_start, st.last_g_chunk
        return st.cursor()

    def _on_hold(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        step, chunk = self._chunk_pos(st, p.get("chunk"))
        self._lane(st, "hold", step, chunk, ev.time)
        self._text(st, step, chunk, ev.time, _LEVEL_ERROR, f"HOLD ({p.get('source')}): {p.get('reason')}")

    def _on_fault(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        step, chunk = st.cursor()
        self._lane(st, "fault", step, chunk, ev.time)
        self._text(
            st, step, chunk, ev.time, _LEVEL_ERROR,
            f"FAULT {p.get('kind')}: {p.get('message')} (upstream {p.get('upstream')}); latched until reset",
        )

    def _on_alarm(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        if p.get("source") == "fault":
            step, chunk = st.cursor()
        else:
            step, chunk = self._chunk_pos(st, p.get("chunk"))
        self._lane(st, "alarm", step, chunk, ev.time)
        self.panels.alarm(st.sid, (step, chunk, ev.time))
        det = p.get("detector") or {}
        detail = ""
        if det:
            statistic = num(det.get("statistic"))
            detail = (f" statistic={statistic:.4g} threshold={num(det.get('threshold')):.4g} "
                      f"n_alarms={det.get('n_alarms')}")
            self.writer.style(st.paths.alarm_marker, lambda: rr.SeriesPoints(
                names=["alarm"], colors=[_LANE_COLORS["alarm"]], markers=["asterisk"], marker_sizes=[6.0]))
            self.writer.add(st.paths.alarm_marker, step, chunk, ev.time, np.array([statistic]))
        self._text(st, step, chunk, ev.time, _LEVEL_WARN, f"ALARM ({p.get('source')}): {p.get('message')}{detail}")

    def _on_reset(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        st.new_episode(p.get("episode"))
        step, chunk = st.cursor()
        cleared = p.get("cleared_fault")
        what = f"; cleared fault {cleared.get('kind')}" if isinstance(cleared, dict) else ""
        self._lane(st, "episode", step, chunk, ev.time)
        self._text(st, step, chunk, ev.time, _LEVEL_INFO,
                   f"episode {st.episode} start (reset{what}; reconnected={p.get('reconnected')})")

    def _on_outcome(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        import rerun as rr

        step, chunk = max(st.next_step - 1, 0), max(st.last_g_chunk, 0)
        success = bool(p.get("success"))
        coverage = num(p.get("coverage"))
        self.writer.style(st.paths.outcome, lambda: rr.SeriesPoints(
            names=list(L.OUTCOME_SERIES), markers=["square", "circle"], marker_sizes=[6.0, 6.0]))
        self.writer.add(st.paths.outcome, step, chunk, ev.time, np.array([1.0 if success else 0.0, coverage]))
        self.panels.outcome(st.sid, success, (step, chunk, ev.time))
        self._text(
            st, step, chunk, ev.time, _LEVEL_INFO if success else _LEVEL_WARN,
            f"episode {p.get('episode', st.episode)} outcome: {'SUCCESS' if success else 'FAILURE'} "
            f"steps={p.get('steps')} coverage={coverage:.3f}",
        )

    def _on_session_end(self, st: SessionState, ev: Event, p: dict[str, Any]) -> None:
        step, chunk = st.cursor()
        self.panels.end(st.sid, str(p.get("reason")), (step, chunk, ev.time))
        self._text(
            st, step, chunk, ev.time, _LEVEL_WARN if p.get("faulted") else _LEVEL_INFO,
            f"session end: {p.get('reason')}; chunks={p.get('chunks')} holds={p.get('holds')} "
            f"violations={p.get('violations')} alarms={p.get('alarms')} faulted={p.get('faulted')} "
            f"duration={num(p.get('duration_s')):.1f}s",
        )

    # ------------------------------------------------------------------ blueprint
    def _update_view(self, st: SessionState) -> None:
        from safecontract.dashboard.blueprint import SessionView

        view = self._views.get(st.sid)
        if view is None:
            title = f"{st.sid[:8]} · {st.contract or 'monitor-only'}"
            view = SessionView(st.sid, title)
            self._views[st.sid] = view
            while len(self._views) > MAX_BLUEPRINT_TABS:
                self._views.popitem(last=False)
        view.action_labels = list(st.labels)
        view.monitor_names = list(st.monitors)
        view.has_camera = st.has_camera
        view.has_state = st.has_state

    def maybe_send_blueprint(self, *, force: bool = False) -> None:
        """Send the blueprint (one tab per recent session) when the views changed (rate-limited: blueprint.py)."""
        from safecontract.dashboard.blueprint import BlueprintSender

        if self._blueprint is None:
            self._blueprint = BlueprintSender()
        self._blueprint.maybe_send(self.writer.rec, list(self._views.values()), force=force)


__all__ = ["MAX_BLUEPRINT_TABS", "EventTranslator"]
