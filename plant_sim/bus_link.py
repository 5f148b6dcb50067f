"""The plant node's door to the bus: send and receive frames, and log both with python-can.

Logging goes through python-can's own writers (``can.Logger`` picks one by suffix: .blf, .asc,
.log, .csv, .trc, .db, .mf4, any of them .gz), so the files open in every tool that reads
python-can logs. Every frame is logged with the stamp the node's clock gives it: wall time in
real time, ``start_wall_time + sim_time`` (+ small increments) in lockstep, so a lockstep log
reads like a real-time recording of the drive.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import can

from controller.bus import CanPort

#: Longest wait for room in the transmit queue (socketcan, hardware); the remote bus ignores it.
SEND_TIMEOUT_S = 0.1


class LogFileError(ValueError):
    """The log file cannot be written (unknown suffix, missing optional writer, bad path)."""


def open_log_writer(path: str | Path) -> can.Listener:
    """A python-can writer for ``path``, chosen by its suffix."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return can.Logger(path)
    except (ValueError, ImportError, OSError) as exc:
        raise LogFileError(f"{path}: cannot log CAN frames there: {exc}") from exc


class BusLink:
    """A :class:`~controller.bus.CanPort` plus an optional log writer.

    ``stamp`` gives the timestamp of the next logged frame (and of sent frames); received frames
    are restamped with it when ``restamp_received`` is true (lockstep), otherwise they keep the
    bus timestamp (real time). Transport failures surface as ``controller.bus.BusError``.
    """

    def __init__(
        self,
        port: CanPort,
        writer: can.Listener | None = None,
        *,
        stamp: Callable[[], float] = time.time,
        restamp_received: bool = False,
    ) -> None:
        self.port = port
        self.writer = writer
        self.stamp = stamp
        self.restamp_received = restamp_received
        self.frames_sent = 0
        self.frames_received = 0
        self.frames_logged = 0
        self._group: list[can.Message] | None = None

    def send(self, can_id: int, data: bytes) -> None:
        """Send one 29-bit frame (and log it).

        Sensor frames may wait up to ``SEND_TIMEOUT_S`` for room in the transmit queue (a
        hardware interface at 250 kbit/s drains ~1 frame per 0.5 ms); a controller never may.
        """
        msg = can.Message(
            arbitration_id=can_id,
            data=data,
            is_extended_id=True,
            timestamp=self.stamp(),
            is_rx=False,
        )
        if self._group is not None:
            self._group.append(msg)
        else:
            self.port.send(msg, timeout=SEND_TIMEOUT_S)
            self.frames_sent += 1
        if self.writer is not None:
            self.writer.on_message_received(msg)
            self.frames_logged += 1

    @contextmanager
    def group(self) -> Iterator[None]:
        """Frames sent inside go out together at the end (``CanPort.send_group``: one write on
        a hub, one ``send`` each on a real bus), in order; a burst wakes the controller once."""
        if self._group is not None:  # nested: the outer group sends
            yield
            return
        self._group = []
        try:
            yield
            msgs = self._group
        finally:
            self._group = None
        if msgs:
            self.port.send_group(msgs, timeout=SEND_TIMEOUT_S)
            self.frames_sent += len(msgs)

    def recv(self, timeout: float | None) -> can.Message | None:
        """Receive one frame (and log it), or ``None`` after ``timeout`` seconds."""
        msg = self.port.recv(timeout)
        if msg is None:
            return None
        self.frames_received += 1
        if self.writer is not None:
            if self.restamp_received or not msg.timestamp:
                msg.timestamp = self.stamp()
            msg.channel = None  # the hub's channel name means nothing in a file
            self.writer.on_message_received(msg)
            self.frames_logged += 1
        return msg

    def close(self) -> None:
        """Flush and close the log (the bus is the caller's)."""
        if self.writer is not None:
            writer, self.writer = self.writer, None
            writer.stop()
