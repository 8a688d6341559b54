"""A robot's request body with its codec named: what the session forwards upstream and the dashboard decodes.

A transport wraps the bytes it received, unchanged, in ``RobotBody(codec, data)``; the session sends
``data`` upstream verbatim and puts ``{"codec", "bytes"}`` on sampled ``chunk`` events (the
dashboard camera hook), where the dashboard decodes it by codec and skips codecs it does not know.
``data`` may be a ``bytearray`` (the openpi door's large frames arrive as one): it is never copied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: openpi's msgpack-numpy (wire/msgpack_numpy.py): a map of str keys to arrays and builtins
MSGPACK_NUMPY = "msgpack-numpy"
#: OpenVLA deploy.py's json-numpy (wire/json_numpy.py): a JSON object, arrays as {"__numpy__", ...}
JSON_NUMPY = "json-numpy"


@dataclass(frozen=True, slots=True)
class RobotBody:
    """One robot request's bytes, exactly as received, and the codec they are written in."""

    codec: str
    data: bytes | bytearray

    def event_value(self) -> dict[str, Any]:
        """The chunk event's ``observation`` value: ``{"codec": str, "bytes": the data}`` (no copy)."""
        return {"codec": self.codec, "bytes": self.data}


__all__ = ["JSON_NUMPY", "MSGPACK_NUMPY", "RobotBody"]
