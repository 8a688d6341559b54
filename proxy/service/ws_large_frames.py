"""Large WebSocket frames in bounded steps, for one robot's 48 MB frame not to stall the others.

websockets (17.x, pinned in requirements.lock) receives a frame with one ``read_exact(length)``
(a copy of the whole payload out of its buffer) and one ``apply_mask`` over it: on this project's
machine about 65 ms of one uninterruptible event-loop step for a 48 MB observation, during which
no other robot is served. ``LargeFrameServerProtocol`` reads a large payload in pieces of
``PIECE_BYTES`` as they arrive and unmasks each piece (the mask is 4-periodic and pieces are
multiples of 4), so the work is spread over the socket reads; frames up to ``PIECE_BYTES`` take
websockets' own path unchanged. ``NoCopyAssembler`` then hands such a payload over as the
``bytearray`` it was read into, without websockets' final ``b"".join`` copy.

``fragments(payload)`` is the send side: a large message as 1 MiB fragments (a fragmented
WebSocket message, RFC 6455 5.4, which every server reassembles), each masked and written on its
own, with the event loop running between them (websockets drains after each fragment).

``_LargeFrameParse.parse`` mirrors ``websockets.protocol.Protocol.parse`` of websockets 17 (same error handling);
only the frame read differs. tests/test_service_relay.py exercises it with frames on both sides of
``PIECE_BYTES``.

That method is adapted from websockets (BSD-3-Clause, Copyright (c) Aymeric Augustin and
contributors; https://github.com/python-websockets/websockets); upgrading websockets past the pinned
version needs a review of this file.
"""

from __future__ import annotations

import asyncio
from collections.abc import Generator, Iterator
from typing import Any

from websockets.asyncio.messages import MAX_FRAGMENTS, Assembler
from websockets.exceptions import ConcurrencyError, PayloadTooBig, ProtocolError, TooManyFragments
from websockets.frames import BINARY, CONT, TEXT, CloseCode, Frame, Opcode
from websockets.protocol import Protocol
from websockets.server import ServerProtocol
from websockets.streams import StreamReader

try:
    from websockets.speedups import apply_mask
except ImportError:  # pragma: no cover  (websockets without its C extension)
    from websockets.utils import apply_mask

PIECE_BYTES = 1 << 20  # 1 MiB: ~1-2 ms of copying and unmasking per piece
FRAGMENT_BYTES = 1 << 20


class _LargeFrameParse(Protocol):
    """The frame loop of ``Protocol.parse``, with ``_parse_frame`` as the frame read."""

    def parse(self) -> Generator[None]:
        try:
            while True:
                if (yield from self.reader.at_eof()):
                    raise EOFError("unexpected end of stream")
                max_size = None
                if self.max_message_size is not None:
                    max_size = (self.max_message_size if self.current_size is None
                                else self.max_message_size - self.current_size)
                if self.max_fragment_size is not None:
                    max_size = self.max_fragment_size if max_size is None else min(max_size, self.max_fragment_size)
                frame = yield from _parse_frame(self.reader, max_size=max_size, extensions=self.extensions)
                if self.debug:
                    self.logger.debug("< %s", frame)
                self.recv_frame(frame)
        except ProtocolError as exc:
            self.fail(CloseCode.PROTOCOL_ERROR, str(exc))
            self.parser_exc = exc
        except EOFError as exc:
            self.fail(CloseCode.ABNORMAL_CLOSURE, str(exc))
            self.parser_exc = exc
        except UnicodeDecodeError as exc:
            self.fail(CloseCode.INVALID_DATA, f"{exc.reason} at position {exc.start}")
            self.parser_exc = exc
        except PayloadTooBig as exc:
            exc.set_current_size(self.current_size)
            self.fail(CloseCode.MESSAGE_TOO_BIG, str(exc))
            self.parser_exc = exc
        except Exception as exc:
            self.logger.error("parser failed", exc_info=True)
            self.fail(CloseCode.INTERNAL_ERROR)  # no exception details: they may be security-sensitive
            self.parser_exc = exc
        yield
        raise AssertionError("parse() shouldn't step after error")


class LargeFrameServerProtocol(ServerProtocol, _LargeFrameParse):
    """websockets' server protocol, reading payloads over ``PIECE_BYTES`` piece by piece.

    ``ServerProtocol.parse`` reads the HTTP request, then calls ``super().parse()``: by this MRO
    (ServerProtocol, _LargeFrameParse, Protocol) that is the frame loop above."""


def _parse_frame(reader: StreamReader, *, max_size: int | None, extensions: list) -> Generator[None, None, Frame]:
    """``websockets.frames.Frame.parse`` for a masked (client-to-server) frame, large payloads in pieces."""
    head1, head2 = yield from reader.read_exact(2)
    fin, rsv1, rsv2, rsv3 = bool(head1 & 0x80), bool(head1 & 0x40), bool(head1 & 0x20), bool(head1 & 0x10)
    try:
        opcode = Opcode(head1 & 0x0F)
    except ValueError as exc:
        raise ProtocolError("invalid opcode") from exc
    if not head2 & 0x80:
        raise ProtocolError("incorrect masking")
    length = head2 & 0x7F
    if length == 126:
        length = int.from_bytes((yield from reader.read_exact(2)), "big")
    elif length == 127:
        length = int.from_bytes((yield from reader.read_exact(8)), "big")
    if max_size is not None and length > max_size:
        raise PayloadTooBig(length, max_size)
    mask = bytes((yield from reader.read_exact(4)))
    if length <= PIECE_BYTES:
        data: bytes | bytearray = apply_mask((yield from reader.read_exact(length)), mask)
    else:
        data = bytearray(length)
        view = memoryview(data)
        done = 0
        while done < length:
            # A piece as soon as it is there: each socket read adds at most 256 KiB to the buffer.
            piece = yield from reader.read_exact(min(PIECE_BYTES, length - done))
            view[done:done + len(piece)] = apply_mask(piece, mask)  # pieces of 4k bytes: same mask phase
            done += len(piece)
        view.release()
    frame = Frame(opcode, data, fin, rsv1, rsv2, rsv3)
    for extension in reversed(extensions or []):
        frame = extension.decode(frame, max_size=max_size)
    frame.check()
    return frame


def fragments(payload: bytes | bytearray | memoryview) -> bytes | bytearray | memoryview | Iterator[memoryview]:
    """What to pass to websockets' ``send``: the payload itself, or over ``2 * FRAGMENT_BYTES`` an
    iterator of ``FRAGMENT_BYTES`` views of it (a fragmented message; no copy)."""
    if len(payload) <= 2 * FRAGMENT_BYTES:
        return payload
    view = memoryview(payload).cast("B")
    return (view[i:i + FRAGMENT_BYTES] for i in range(0, len(view), FRAGMENT_BYTES))


class NoCopyAssembler(Assembler):
    """websockets' message assembler, except that a single-frame binary message whose payload is a
    ``bytearray`` (a large frame read by ``_parse_frame``) is returned as it is: websockets'
    ``b"".join`` would copy it in one step (~30 ms for 48 MB here). Otherwise ``Assembler.get`` of
    websockets 17, unchanged."""

    async def get(self, decode: bool | None = None) -> Any:
        if self.get_in_progress:
            raise ConcurrencyError("get() or get_iter() is already running")
        self.get_in_progress = True
        try:
            frame = await self.frames.get(not self.closed)
            self.maybe_resume()
            assert frame.opcode is TEXT or frame.opcode is BINARY
            if decode is None:
                decode = frame.opcode is TEXT
            frames = [frame]
            while not frame.fin:
                try:
                    frame = await self.frames.get(not self.closed)
                except asyncio.CancelledError:
                    self.frames.put_back(frames)  # a later get() returns them
                    raise
                self.maybe_resume()
                assert frame.opcode is CONT
                if len(frames) >= MAX_FRAGMENTS:
                    raise TooManyFragments(MAX_FRAGMENTS)
                frames.append(frame)
        finally:
            self.get_in_progress = False
        if not decode and len(frames) == 1 and isinstance(frames[0].data, bytearray):
            return frames[0].data
        data = b"".join(frame.data for frame in frames)
        return data.decode() if decode else data
