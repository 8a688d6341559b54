"""Entity tree, timelines and the entity/rate budget of the Rerun dashboard.

Everything the sink logs lives under one subtree per proxy session::

    /sessions/{sid}/actions/{joint}      Scalars [raw, enforced, lower, upper] per executed step
                                         (a joint *group* when D > MAX_ACTION_ENTITIES, 4 series per joint)
    /sessions/{sid}/violations/{kind}    SeriesPoints marker per violation, value = joint index
    /sessions/{sid}/events/{lane}        SeriesPoints markers: episode, hold, fault, alarm
    /sessions/{sid}/monitors/{name}      Scalars, one value per chunk (streaming monitor after the chunk)
    /sessions/{sid}/detector/p_value     Scalars, conformal p-value of every executed raw step
    /sessions/{sid}/detector/cusum       Scalars [statistic, threshold], one row per chunk
    /sessions/{sid}/detector/alarms      SeriesPoints at the CUSUM statistic of each detector alarm
    /sessions/{sid}/timing               Scalars [upstream_ms, guard_ms, total_ms], one row per chunk
    /sessions/{sid}/outcome              Scalars [success (0/1), coverage], one row per `outcome` event
    /sessions/{sid}/camera               Image, when a chunk event carries ``payload["image"]``
    /sessions/{sid}/camera/{key}         EncodedImage (JPEG): camera frames of the robot's own observation
                                         (``payload["observation"]``, decoded by codec in observation.py)
    /sessions/{sid}/state                Scalars: the observation's state vector, at the chunk's first step
    /sessions/{sid}/panel                TextDocument (markdown): contract, recommended monitors, alarm state
    /sessions/{sid}/log                  TextLog: session/episode lifecycle, violations, holds, faults, alarms

Timelines: ``step`` (sequence, the session-global executed-step index: episode resets do not restart
it), ``chunk`` (sequence, session-global chunk index) and ``wall`` (timestamp, the event's Unix time).

Budget (rerun#8101: viewer ingestion slows past ~150 scalar entities; rerun#5904: Scalars are meant
for recent real-time windows): at most ``MAX_ACTION_ENTITIES + MAX_MONITOR_ENTITIES + 18`` entities per
session (ALOHA, D = 14 with the guard's monitor set: about 40), and every entity gets **one**
``send_columns`` call per worker batch, however many chunks and steps the batch holds. Camera frames
are rate-limited to ``IMAGE_MAX_HZ`` per session.
"""

from __future__ import annotations

import math
import re

#: Per-joint action entities per session; more joints are packed into this many groups.
MAX_ACTION_ENTITIES = 32
#: Monitor entities per session (the guard has about a dozen); further names are not logged.
MAX_MONITOR_ENTITIES = 24
#: Camera frames per second per session (an image is ~100x the bytes of a chunk's scalars).
IMAGE_MAX_HZ = 5.0

TIMELINE_STEP = "step"
TIMELINE_CHUNK = "chunk"
TIMELINE_WALL = "wall"

#: Series of one joint inside an action entity, in this order.
ACTION_SERIES = ("raw", "enforced", "lower", "upper")
#: Marker lanes of /sessions/{sid}/events/{lane} and the constant y value of each lane.
EVENT_LANES = {"episode": 0.0, "hold": 1.0, "fault": 2.0, "alarm": 3.0}
CUSUM_SERIES = ("statistic", "threshold")
TIMING_SERIES = ("upstream_ms", "guard_ms", "total_ms")
OUTCOME_SERIES = ("success", "coverage")

_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


def path_part(name: str) -> str:
    """A name made safe as one entity-path component (no '/', spaces or quotes)."""
    cleaned = _UNSAFE.sub("_", str(name)).strip("_.")
    return cleaned or "_"


def session_root(session_id: str) -> str:
    return f"/sessions/{path_part(session_id)}"


def joint_groups(dim: int, max_entities: int = MAX_ACTION_ENTITIES) -> list[list[int]]:
    """Joint indices per action entity: one joint each while dim <= max_entities, else packed."""
    if dim < 1:
        return []
    size = max(1, math.ceil(dim / max_entities))
    return [list(range(i, min(dim, i + size))) for i in range(0, dim, size)]


def default_joint_names(dim: int) -> list[str]:
    return [f"j{i}" for i in range(dim)]


def group_label(group: list[int], names: list[str]) -> str:
    """Entity name of a joint group: the joint's name, or 'first..last' for a packed group."""
    if len(group) == 1:
        return path_part(names[group[0]])
    return f"{path_part(names[group[0]])}..{path_part(names[group[-1]])}"


class Paths:
    """Entity paths of one session (see the module docstring)."""

    def __init__(self, session_id: str) -> None:
        self.root = session_root(session_id)
        self.log = f"{self.root}/log"
        self.p_value = f"{self.root}/detector/p_value"
        self.cusum = f"{self.root}/detector/cusum"
        self.alarm_marker = f"{self.root}/detector/alarms"
        self.timing = f"{self.root}/timing"
        self.outcome = f"{self.root}/outcome"
        self.camera = f"{self.root}/camera"
        self.state = f"{self.root}/state"
        self.panel = f"{self.root}/panel"

    def camera_key(self, key: str) -> str:
        """A camera of the robot's observation (e.g. "observation.images.top")."""
        return f"{self.camera}/{path_part(key)}"

    def action(self, label: str) -> str:
        return f"{self.root}/actions/{label}"

    def monitor(self, name: str) -> str:
        return f"{self.root}/monitors/{path_part(name)}"

    def violation(self, kind: str) -> str:
        return f"{self.root}/violations/{path_part(kind)}"

    def event(self, lane: str) -> str:
        return f"{self.root}/events/{lane}"
