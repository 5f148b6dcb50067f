"""The python-can-remote 0.3.0 wire format, one batch at a time.

The stock client (``can_remote.client.RemoteBus``) and server write one websocket message per
CAN frame with its own ``sendall`` (on loopback each one wakes the reader: a context switch per
frame), and read one with a ``select`` and three ``recv`` calls, unmasking byte by byte in
Python. A lockstep control period moves ~15 frames in two groups (the plant's burst, the
controller's command group), so that per-frame cost dominated a period (docs/plant_node.md).

This module speaks the *same* protocol, ``can.binary+json.v1``: every CAN frame is still one
websocket binary message (``0x01`` + ``>dIBB`` timestamp, id, DLC, flags + data), so any
python-can-remote peer reads what it writes. It only changes how many frames go per system
call: :func:`encode_frames` packs a group into one buffer for one ``sendall``, and
:class:`FrameReader` parses every complete message in what one ``recv`` returned.
"""

from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Iterable

import can

#: can_remote.protocol.BINARY_MSG_STRUCT: timestamp, arbitration id, DLC, flags.
BINARY_STRUCT = struct.Struct(">dIBB")
BINARY_MESSAGE_TYPE = 1
#: Bytes before the data in a binary message: type, timestamp, id, DLC, flags.
BINARY_HEADER = 1 + BINARY_STRUCT.size
STAMP = struct.Struct(">d")
#: Arbitration id and flags of a binary message, unpacked at offset 9 (after type and timestamp;
#: the DLC byte between them is skipped).
ID_FLAGS = struct.Struct(">I1xB")
TEXT, BINARY, CLOSE, PING, PONG = 0x1, 0x2, 0x8, 0x9, 0xA
IS_EXTENDED_ID, IS_REMOTE_FRAME, IS_ERROR_FRAME = 0x1, 0x2, 0x4
IS_FD, IS_BRS, IS_ESI = 0x8, 0x10, 0x20
#: Bytes asked of one ``recv``: a whole period's frames (~30 bytes each) and far more.
RECV_BYTES = 1 << 16


def flags_of(msg: can.Message) -> int:
    """The protocol's flag byte for ``msg``."""
    return (
        (IS_EXTENDED_ID if msg.is_extended_id else 0)
        | (IS_REMOTE_FRAME if msg.is_remote_frame else 0)
        | (IS_ERROR_FRAME if msg.is_error_frame else 0)
        | (IS_FD if msg.is_fd else 0)
        | (IS_BRS if msg.bitrate_switch else 0)
        | (IS_ESI if msg.error_state_indicator else 0)
    )


def binary_payload(timestamp: float, can_id: int, dlc: int, flags: int, data: bytes) -> bytes:
    """One CAN frame as the protocol's binary message payload."""
    return b"\x01" + BINARY_STRUCT.pack(timestamp, can_id, dlc, flags) + data


def payload_of(msg: can.Message) -> bytes:
    """``msg`` as a binary message payload."""
    return binary_payload(
        msg.timestamp, msg.arbitration_id, msg.dlc, flags_of(msg), bytes(msg.data)
    )


def ws_frame(opcode: int, payload: bytes, mask: bool) -> bytes:
    """One websocket frame (RFC 6455). Clients mask (a random key per frame), servers do not."""
    n = len(payload)
    if n <= 125:
        head = bytes((0x80 | opcode, (0x80 if mask else 0) | n))
    elif n <= 0xFFFF:
        head = bytes((0x80 | opcode, (0x80 if mask else 0) | 126)) + struct.pack(">H", n)
    else:
        head = bytes((0x80 | opcode, (0x80 if mask else 0) | 127)) + struct.pack(">Q", n)
    if not mask:
        return head + payload
    key = os.urandom(4)
    return head + key + _xor(payload, key)


def _xor(data: bytes | bytearray | memoryview, key: bytes) -> bytes:
    """``data`` XOR the repeated 4-byte ``key`` (one big-integer operation, not a byte loop)."""
    n = len(data)
    if n == 0:
        return b""
    stream = (key * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "big") ^ int.from_bytes(stream, "big")).to_bytes(n, "big")


_HEAD = struct.Struct(">BdIBB")  # type, timestamp, id, DLC, flags
#: Longest binary payload the fast path frames (classic CAN 23 bytes, CAN FD 79).
_SHORT = 80


def encode_frames(msgs: Iterable[can.Message], mask: bool) -> bytes:
    """A group of CAN frames as consecutive websocket binary messages, for one ``sendall``.

    A client masks every frame (one random key per group: the key only has to be unknown to
    intermediaries, RFC 6455 section 10.3, and there are none on 127.0.0.1)."""
    out = bytearray()
    if mask:
        key = os.urandom(4)
        stream = int.from_bytes(key * (_SHORT // 4), "big")
    for m in msgs:
        flags = IS_EXTENDED_ID if m.is_extended_id else 0
        if m.is_remote_frame or m.is_error_frame or m.is_fd:
            flags = flags_of(m)
        p = _HEAD.pack(BINARY_MESSAGE_TYPE, m.timestamp, m.arbitration_id, m.dlc, flags) + m.data
        n = len(p)
        if n > _SHORT:
            out += ws_frame(BINARY, bytes(p), mask)
        elif mask:
            out += bytes((0x80 | BINARY, 0x80 | n))
            out += key
            out += (int.from_bytes(p, "big") ^ (stream >> (8 * (_SHORT - n)))).to_bytes(n, "big")
        else:
            out += bytes((0x80 | BINARY, n))
            out += p
    return bytes(out)


def message_of_binary(payload: bytes | bytearray | memoryview) -> can.Message | None:
    """A binary protocol message as a ``can.Message`` (None for another message type)."""
    if len(payload) < 1 + BINARY_STRUCT.size or payload[0] != BINARY_MESSAGE_TYPE:
        return None
    timestamp, can_id, dlc, flags = BINARY_STRUCT.unpack_from(payload, 1)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id,
        dlc=dlc,
        is_extended_id=bool(flags & IS_EXTENDED_ID),
        is_remote_frame=bool(flags & IS_REMOTE_FRAME),
        is_error_frame=bool(flags & IS_ERROR_FRAME),
        is_fd=bool(flags & IS_FD),
        bitrate_switch=bool(flags & IS_BRS),
        error_state_indicator=bool(flags & IS_ESI),
        data=bytes(payload[1 + BINARY_STRUCT.size :]),
        check=False,
    )


def json_message(msg: can.Message, timestamp: float | None = None) -> str:
    """A CAN frame as the protocol's JSON ``message`` event (``can.json.v1`` peers)."""
    payload = {
        "timestamp": msg.timestamp if timestamp is None else timestamp,
        "arbitration_id": msg.arbitration_id,
        "is_extended_id": msg.is_extended_id,
        "is_remote_frame": msg.is_remote_frame,
        "is_error_frame": msg.is_error_frame,
        "dlc": msg.dlc,
        "data": list(msg.data),
    }
    if msg.is_fd:
        payload["is_fd"] = True
        payload["bitrate_switch"] = msg.bitrate_switch
        payload["error_state_indicator"] = msg.error_state_indicator
    return json.dumps({"type": "message", "payload": payload})


class FrameReader:
    """Splits a byte stream into websocket frames; keeps an incomplete tail for the next feed."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        """Append ``data``; return every complete ``(opcode, unmasked payload)``.

        Fragmented messages are not used by python-can-remote (it never sends them)."""
        buf = self._buf
        buf += data
        out: list[tuple[int, bytes]] = []
        pos, end = 0, len(buf)
        while end - pos >= 2:
            b1, b2 = buf[pos], buf[pos + 1]
            if b2 < 126:  # the common case: a short unmasked frame (from a server)
                q = pos + 2 + b2
                if q > end:
                    break
                out.append((b1 & 0x0F, bytes(buf[pos + 2 : q])))
                pos = q
                continue
            n, p = b2 & 0x7F, pos + 2
            if n == 126:
                if end - p < 2:
                    break
                (n,) = struct.unpack_from(">H", buf, p)
                p += 2
            elif n == 127:
                if end - p < 8:
                    break
                (n,) = struct.unpack_from(">Q", buf, p)
                p += 8
            masked = b2 & 0x80
            if end - p < (4 if masked else 0) + n:
                break
            if masked:
                key = bytes(buf[p : p + 4])
                p += 4
                payload = _xor(buf[p : p + n], key)
            else:
                payload = bytes(buf[p : p + n])
            out.append((b1 & 0x0F, payload))
            pos = p + n
        del buf[:pos]
        return out


def now() -> float:
    """The relay's timestamp for a frame (as python-can's virtual bus stamps on send)."""
    return time.time()
