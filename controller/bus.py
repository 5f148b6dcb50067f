"""Open the CAN bus the way python-can users expect, and fail with an error that says what to do.

Configuration follows python-can: explicit ``-i/--interface``, ``-c/--channel`` and
``-b/--bitrate`` flags win, then python-can's own sources (``can.rc``, ``CAN_INTERFACE`` /
``CAN_CHANNEL`` / ``CAN_BITRATE``, ``~/.canrc`` ...). With nothing configured the default is
``socketcan`` on ``vcan0``. The resolved bus is returned in :class:`BusConfig` so every command
prints what it opened before it sends anything.

Machines without kernel CAN (macOS, Windows, containers, CI) use a python-can-remote hub:
``ecoshift hub`` in one terminal, then ``-i remote -c ws://127.0.0.1:PORT/`` everywhere else.
The remote transport raises ``WebsocketClosed``, ``BrokenPipeError`` or
``ConnectionRefusedError``, which are not ``can.CanError``; :class:`CanPort` maps them and
python-can's own errors to one :class:`BusError`.
"""

from __future__ import annotations

import argparse
import errno
import json
import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import can

from controller import remote_wire

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"

VCAN_HINT = "sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0"
HUB_HINT = "ecoshift hub   (then pass -i remote -c ws://127.0.0.1:54701/)"


class BusError(RuntimeError):
    """The bus failed (send/receive/transport). Raised instead of the backend's own types."""


class BusUnavailableError(BusError):
    """No bus could be opened; the message says what is missing and what to run."""


def _transport_errors() -> tuple[type[BaseException], ...]:
    # ValueError: the remote client selects on its socket after the hub closed it (fd -1)
    errors: list[type[BaseException]] = [can.CanError, OSError, EOFError, ValueError]
    try:
        from can_remote.protocol import RemoteError
        from can_remote.websocket import WebsocketClosed

        errors += [WebsocketClosed, RemoteError]
    except ImportError:  # python-can-remote is a dependency, but keep the module importable
        pass
    return tuple(errors)


#: Everything a bus backend may raise for a broken transport (BrokenPipeError,
#: ConnectionRefusedError and ConnectionResetError are OSErrors).
TRANSPORT_ERRORS = _transport_errors()


@dataclass(frozen=True)
class BusConfig:
    """The resolved bus: what was opened, for the start-up line and run summaries."""

    interface: str
    channel: Any
    bitrate: int | None
    extra: dict

    def describe(self) -> str:
        rate = f" at {self.bitrate} bit/s" if self.bitrate else ""
        return f"{self.interface}:{self.channel}{rate}"


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The python-can tools' bus flags, with the same names."""
    g = parser.add_argument_group("CAN bus (python-can configuration applies when omitted)")
    g.add_argument(
        "-i",
        "--interface",
        help=f"python-can interface, e.g. socketcan, virtual, remote (default {DEFAULT_INTERFACE})",
    )
    g.add_argument(
        "-c",
        "--channel",
        help=f"channel, e.g. vcan0 or ws://127.0.0.1:54701/ (default {DEFAULT_CHANNEL})",
    )
    g.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s (hardware interfaces)")


def resolve_config(
    interface: str | None = None, channel: Any = None, bitrate: int | None = None, **extra: Any
) -> BusConfig:
    """Merge explicit arguments over python-can's configuration, then apply our default."""
    given: dict[str, Any] = {k: v for k, v in extra.items() if v is not None}
    if interface:
        given["interface"] = interface
    if channel is not None:
        given["channel"] = channel
    if bitrate:
        given["bitrate"] = bitrate
    try:
        cfg = dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError as exc:
        if "interface" in given:
            raise BusUnavailableError(f"unknown CAN interface {interface!r}: {exc}") from exc
        # nothing configured anywhere: python-can refuses "None", we default to socketcan
        cfg = dict(can.util.load_config(config={**given, "interface": DEFAULT_INTERFACE}))
    iface = cfg.pop("interface", None) or DEFAULT_INTERFACE
    chan = cfg.pop("channel", None)
    if chan is None and iface == DEFAULT_INTERFACE:
        chan = DEFAULT_CHANNEL
    rate = cfg.pop("bitrate", None)
    return BusConfig(iface, chan, rate, cfg)


def _unavailable_message(cfg: BusConfig, exc: BaseException) -> str:
    if cfg.interface == "socketcan":
        if not hasattr(socket, "AF_CAN"):
            what = "this system has no SocketCAN (no AF_CAN socket family)"
        else:
            what = f"the SocketCAN interface {cfg.channel!r} does not exist or is down"
        return (
            f"cannot open CAN bus {cfg.describe()}: {what} ({exc}).\n"
            f"  On Linux create a virtual bus:  {VCAN_HINT}\n"
            f"  Without kernel CAN, start a hub: {HUB_HINT}"
        )
    if cfg.interface == "remote":
        return (
            f"cannot reach the CAN hub at {cfg.channel} ({exc}).\n"
            f"  Start one with: ecoshift hub --port PORT   (it listens on 127.0.0.1 only)"
        )
    return f"cannot open CAN bus {cfg.describe()}: {exc}"


def open_bus(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    *,
    receive_own_messages: bool = False,
    can_filters: list[dict] | None = None,
    **extra: Any,
) -> CanPort:
    """Open the bus and wrap it in a :class:`CanPort`."""
    cfg = resolve_config(interface, channel, bitrate, **extra)
    kwargs: dict[str, Any] = dict(cfg.extra)
    if cfg.bitrate:
        kwargs["bitrate"] = cfg.bitrate
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    if can_filters is not None:
        kwargs["can_filters"] = can_filters
    try:
        bus = can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
    except can.CanInterfaceNotImplementedError as exc:
        raise BusUnavailableError(_unavailable_message(cfg, exc)) from exc
    except TRANSPORT_ERRORS as exc:
        raise BusUnavailableError(_unavailable_message(cfg, exc)) from exc
    return CanPort(bus, cfg)


class CanPort:
    """A python-can bus whose failures all surface as :class:`BusError`.

    ``send`` never queues a stale command: it uses a zero timeout by default and raises on
    failure, so the caller (the controller's supervisor) decides what a failed send means.
    :meth:`send_group` sends frames that belong together (a sensor burst, a command group):
    one ``send`` each on a real bus; on a python-can-remote hub one write for all of them,
    read back in one go (:class:`RemoteIO`).
    """

    def __init__(self, bus: can.BusABC, config: BusConfig):
        self.bus = bus
        self.config = config
        self.sent = 0
        self.received = 0
        self._remote = RemoteIO.of(bus)

    def send(self, msg: can.Message, timeout: float | None = 0.0) -> None:
        try:
            self.bus.send(msg, timeout=timeout)
        except TRANSPORT_ERRORS as exc:
            raise BusError(f"send failed on {self.config.describe()}: {exc!r}") from exc
        self.sent += 1

    def send_group(self, msgs: list[can.Message], timeout: float | None = 0.0) -> None:
        """Send ``msgs`` in order, back to back (see the class docstring)."""
        if self._remote is None:
            for msg in msgs:
                self.send(msg, timeout)
            return
        try:
            self._remote.send_group(msgs)
        except TRANSPORT_ERRORS as exc:
            raise BusError(f"send failed on {self.config.describe()}: {exc!r}") from exc
        self.sent += len(msgs)

    def send_frame(self, can_id: int, data: bytes, timestamp: float = 0.0) -> None:
        self.send(
            can.Message(arbitration_id=can_id, data=data, is_extended_id=True, timestamp=timestamp)
        )

    def recv(self, timeout: float | None = None) -> can.Message | None:
        try:
            if self._remote is not None:
                msg = self._remote.recv(timeout)
            else:
                msg = self.bus.recv(timeout)
        except TRANSPORT_ERRORS as exc:
            raise BusError(f"receive failed on {self.config.describe()}: {exc!r}") from exc
        if msg is not None:
            self.received += 1
        return msg

    def set_filters(self, filters: list[dict] | None) -> None:
        self.bus.set_filters(filters)

    def shutdown(self) -> None:
        try:
            self.bus.shutdown()
        except TRANSPORT_ERRORS:
            # the transport is already gone; mark it so python-can's __del__ does not retry
            self.bus._is_shutdown = True

    def __enter__(self) -> CanPort:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    def __repr__(self) -> str:
        return f"CanPort({self.config.describe()})"


class RemoteIO:
    """Batched I/O on a python-can-remote client connection (same wire protocol, see
    :mod:`controller.remote_wire`): a group of frames in one ``sendall``; every frame that one
    ``recv`` returned parsed at once and handed out one by one, so a burst of N frames costs
    one wake-up and one system call instead of N ``select`` + 3N ``recv``."""

    def __init__(self, bus: can.BusABC) -> None:
        proto = bus.remote_protocol
        self._ws = proto._ws
        self._sock = self._ws.socket
        # a group is one write: send it now, do not wait for the previous one's ACK (Nagle)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._reader = remote_wire.FrameReader()
        self._pending: deque[can.Message] = deque()
        self._error: BaseException | None = None

    @classmethod
    def of(cls, bus: can.BusABC) -> RemoteIO | None:
        """A RemoteIO for a python-can-remote bus speaking the binary protocol, else None."""
        proto = getattr(bus, "remote_protocol", None)
        ws = getattr(proto, "_ws", None)
        if not getattr(proto, "_use_binary", False) or not hasattr(ws, "_send_lock"):
            return None
        return cls(bus)

    def send_group(self, msgs: list[can.Message]) -> None:
        buf = remote_wire.encode_frames(msgs, mask=True)
        with self._ws._send_lock:
            if not self._ws.closed:  # as the stock client: nothing is sent after close
                self._sock.sendall(buf)

    def recv(self, timeout: float | None) -> can.Message | None:
        pending = self._pending
        if pending:
            return pending.popleft()
        if self._error is not None:
            raise self._error
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not select.select([self._sock], [], [], wait)[0]:
                return None
            data = self._sock.recv(remote_wire.RECV_BYTES)
            if not data:
                from can_remote.websocket import WebsocketClosed

                raise WebsocketClosed(1006, "Socket closed unexpectedly")
            for opcode, payload in self._reader.feed(data):
                self._handle(opcode, payload)
            if pending:
                return pending.popleft()
            if self._error is not None:
                raise self._error
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _handle(self, opcode: int, payload: bytes) -> None:
        """One websocket message, as ``can_remote``'s protocol and websocket treat it."""
        if self._error is not None:
            return
        if opcode == remote_wire.BINARY:
            msg = remote_wire.message_of_binary(payload)
            if msg is not None:
                self._pending.append(msg)
        elif opcode == remote_wire.TEXT:
            from can_remote.protocol import RemoteError

            event = json.loads(payload.decode("utf-8"))
            if isinstance(event, dict) and event.get("type") == "error":
                self._error = RemoteError(event.get("payload"))
            elif isinstance(event, dict) and event.get("type") == "message":
                self._pending.append(can.Message(**event["payload"]))
        elif opcode == remote_wire.PING:
            self._ws.send_frame(remote_wire.PONG, payload)
        elif opcode == remote_wire.CLOSE:
            from can_remote.websocket import WebsocketClosed

            status, reason = 1000, ""
            if len(payload) >= 2:
                (status,) = struct.unpack_from(">H", payload)
                reason = payload[2:].decode("utf-8", "replace")
            self._ws.close(status, reason)
            self._sock.close()
            self._error = WebsocketClosed(status, reason)


def socketcan_available(channel: str = DEFAULT_CHANNEL) -> tuple[bool, str]:
    """Whether an AF_CAN raw socket opens and ``channel`` exists (for skipping tests)."""
    if not hasattr(socket, "AF_CAN"):
        return False, "no AF_CAN socket family on this system"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"AF_CAN raw socket does not open: {exc}"
    try:
        s.bind((channel,))
    except OSError as exc:
        reason = "does not exist" if exc.errno in (errno.ENODEV, errno.ENXIO) else str(exc)
        return False, f"SocketCAN interface {channel} {reason}"
    finally:
        s.close()
    return True, ""
