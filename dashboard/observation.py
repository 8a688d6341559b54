"""What the robot sees, on the dashboard: camera frames and state from the robot's own observation.

The proxy never decodes an observation for the dashboard. Its camera hook (``proxy/service/
robot_session.py``, "dashboard camera hook") puts the robot's observation bytes, exactly as the robot
sent them, with their codec (``proxy/service/robot_body.py``), on at most 2 chunk events per second
per session, as ``payload["observation"] = {"codec": str, "bytes": bytes}``. This module decodes them
by codec on the sink's worker (in its child process by default, ``isolation.py``), off the request
path: ``msgpack-numpy`` (openpi's robots) and ``json-numpy`` (OpenVLA's ``{"image": array,
"instruction": str}``, or deploy.py's ``{"encoded": that as a JSON string}``); another codec is
skipped (``ObservationDecoder.skipped``), never guessed at.

* camera frames: every uint8 array whose key names an image (``observation.image``,
  ``observation.images.<camera>``, LeRobot's keys; anything with "image" or "pixels" in it) of shape
  (H, W), (H, W, 1|3|4) or CHW (1|3, H, W) -> ``/sessions/{sid}/camera/{key}`` as a JPEG-compressed
  ``rr.EncodedImage`` (~20x smaller than raw pixels in the .rrd);
* state: ``observation.state`` (or ``state``), a finite 1-D float vector of at most 64 values ->
  ``/sessions/{sid}/state`` Scalars, logged at the first step of the chunk the observation asked for.

A frame that does not decode is skipped and counted (``ObservationDecoder.errors``), never raised.
"""

from __future__ import annotations

from typing import Any

import numpy as np

STATE_KEYS = ("observation.state", "state")
MAX_STATE_DIM = 64
JPEG_QUALITY = 80
# The codec names of proxy/service/robot_body.py (not imported: the sink's child process stays light).
MSGPACK_NUMPY = "msgpack-numpy"
JSON_NUMPY = "json-numpy"


def as_frame(value: Any) -> np.ndarray | None:
    """An (H, W) or (H, W, C) uint8 image from an observation value, else None (CHW is transposed)."""
    if not isinstance(value, np.ndarray) or value.dtype != np.uint8 or value.ndim not in (2, 3) or value.size == 0:
        return None
    if value.ndim == 3 and value.shape[0] in (1, 3) and value.shape[2] not in (1, 3, 4):
        value = np.transpose(value, (1, 2, 0))  # LeRobot CHW -> HWC
    if value.ndim == 3 and value.shape[2] == 1:
        value = value[:, :, 0]
    if value.ndim == 3 and value.shape[2] not in (3, 4):
        return None
    return np.ascontiguousarray(value)


def is_image_key(key: str) -> bool:
    k = key.lower()
    return "image" in k or "pixels" in k


def state_vector(obs: dict[str, Any]) -> np.ndarray | None:
    """The robot's state vector (float64) from the observation, or None."""
    for key in STATE_KEYS:
        v = obs.get(key)
        if isinstance(v, np.ndarray) and v.dtype.kind in "fiu" and v.ndim == 1 and 1 <= v.size <= MAX_STATE_DIM:
            a = v.astype(np.float64)
            if np.all(np.isfinite(a)):
                return a
    return None


def _unpack_msgpack(data: bytes) -> Any:
    from safecontract.wire.msgpack_numpy import unpackb

    return unpackb(data)


def _unpack_json_numpy(data: bytes) -> Any:
    import json

    from safecontract.wire.json_numpy import _hook

    obs = json.loads(data, object_hook=_hook)
    encoded = obs.get("encoded") if isinstance(obs, dict) else None
    if isinstance(encoded, str):  # deploy.py's double-encoded form
        obs = json.loads(encoded, object_hook=_hook)
    return obs


_DECODERS = {MSGPACK_NUMPY: _unpack_msgpack, JSON_NUMPY: _unpack_json_numpy}


class ObservationDecoder:
    """Decodes observation bodies into (frames by key, state); counts what it could not decode."""

    def __init__(self) -> None:
        self.decoded = 0
        self.errors = 0
        self.skipped = 0  # bodies of a codec this module does not decode

    def decode(self, body: Any) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """(frames, state) of ``{"codec": str, "bytes": bytes}``; ({}, None) when it cannot be read."""
        codec = body.get("codec") if isinstance(body, dict) else None
        data = body.get("bytes") if isinstance(body, dict) else None
        unpack = _DECODERS.get(codec) if isinstance(codec, str) else None
        if unpack is None:
            self.skipped += 1
            return {}, None
        if not isinstance(data, (bytes, bytearray, memoryview)):
            self.errors += 1
            return {}, None
        try:
            obs = unpack(bytes(data))
        except Exception:  # noqa: BLE001 - a frame the dashboard cannot read is skipped, never raised
            self.errors += 1
            return {}, None
        if not isinstance(obs, dict):
            self.errors += 1
            return {}, None
        self.decoded += 1
        frames = {}
        for key, value in obs.items():
            if isinstance(key, str) and is_image_key(key):
                frame = as_frame(value)
                if frame is not None:
                    frames[key] = frame
        return frames, state_vector(obs)


def frame_archetype(frame: np.ndarray) -> Any:
    """The Rerun archetype of one frame: JPEG-compressed when it is RGB or grayscale, else raw."""
    import rerun as rr

    image = rr.Image(frame)
    if frame.ndim == 2 or frame.shape[2] == 3:
        return image.compress(jpeg_quality=JPEG_QUALITY)
    return image


def log_observation(writer: Any, decoder: ObservationDecoder, st: Any, body: Any, step: int, chunk: int,
                    wall: float) -> None:
    """Log the camera frames (at ``step``) and the state vector of one observation body
    (``{"codec", "bytes"}``, the chunk event's ``observation``).

    ``writer``: the translator's ColumnWriter; ``st``: the session's SessionState (columns.py).
    """
    import rerun as rr

    from safecontract.dashboard import layout as L

    frames, state = decoder.decode(body)
    rec = writer.rec
    if frames and rec is not None:
        st.has_camera = True
        rec.set_time(L.TIMELINE_STEP, sequence=step)
        rec.set_time(L.TIMELINE_CHUNK, sequence=chunk)
        rec.set_time(L.TIMELINE_WALL, timestamp=wall)
        for key, frame in frames.items():
            rec.log(st.paths.camera_key(key), frame_archetype(frame))
    if state is not None:
        names = st.names if len(st.names) == state.size else [f"s{i}" for i in range(state.size)]
        writer.style(st.paths.state, lambda n=names: rr.SeriesLines(names=[f"state {x}" for x in n]))
        writer.add(st.paths.state, step, chunk, wall, state[None, :])
        st.has_state = True


__all__ = ["JPEG_QUALITY", "JSON_NUMPY", "MSGPACK_NUMPY", "ObservationDecoder", "as_frame", "frame_archetype",
           "is_image_key", "log_observation",
           "state_vector"]
