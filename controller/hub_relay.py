"""The hub's relay: python-can-remote's server protocol with a direct fan-out.

python-can-remote's own server gives every client a python-can virtual bus and two threads:
one reads the client's frames and sends each on the virtual bus (a ``deepcopy`` and a queue per
other client), one per client takes them off its queue and writes each with its own
``sendall``. A frame therefore crosses two thread hand-offs in the hub and wakes the receiving
process once per frame.

Here the thread that reads a client's socket parses everything one ``recv`` returned and
writes it, filtered, to every other client in one write per client (frames in order, each still
one websocket message of the same protocol, stamped with the hub's clock as the virtual bus
does). Acceptance filters (``can_filters``) and ``receive_own_messages`` from the client's bus
request are applied here, as the virtual bus applied them. A client that does not read (a
stopped process) never holds the others up: its frames wait in its own outbox, written by its
own thread, and beyond ``OUTBOX_LIMIT`` bytes new frames for it are dropped (counted), like a
CAN controller whose receive buffer overflows.

Cyclic transmission (``periodic_start`` / ``periodic_stop``) is supported with a thread per
task, as python-can's virtual bus does it.
"""

from __future__ import annotations

import json
import logging
import select
import socket
import struct
import threading
from http.server import HTTPServer
from socketserver import ThreadingMixIn

import can
from can_remote.server import ClientRequestHandler
from can_remote.websocket import WebSocket, get_accept_key

from controller import remote_wire as rw

LOGGER = logging.getLogger(__name__)

#: Bytes a non-reading client may have waiting in the hub before its new frames are dropped.
OUTBOX_LIMIT = 8 << 20


class _Filter:
    """python-can's acceptance filter semantics (``BusABC._matches_filters``)."""

    def __init__(self, filters: list[dict] | None) -> None:
        self.filters = [
            (int(f["can_id"]), int(f["can_mask"]), f.get("extended")) for f in filters or ()
        ]

    def __call__(self, can_id: int, extended: bool) -> bool:
        if not self.filters:
            return True
        for fid, mask, ext in self.filters:
            if ext is not None and ext != extended:
                continue
            if (fid ^ can_id) & mask == 0:
                return True
        return False


class RelayClient:
    """One connected client: its socket, its filters, its outbox."""

    def __init__(self, server: RelayServer, ws: WebSocket) -> None:
        self.server = server
        self.ws = ws
        self.sock = ws.socket
        self.binary = ws.protocol == "can.binary+json.v1"
        self.filter = _Filter(None)
        self.own = False
        self.dropped = 0
        self._lock = threading.Lock()
        self._outbox = bytearray()
        self._wake = threading.Condition(self._lock)
        self._closed = False
        self._writing = False
        self._tasks: dict[int, threading.Event] = {}
        self._reader = rw.FrameReader()

    # ------------------------------------------------------------------ out
    def put(self, data: bytes) -> None:
        """Queue ``data`` for this client; written at once when nothing is waiting before it."""
        with self._lock:
            if self._closed:
                return
            if self._outbox or self._writing:
                if len(self._outbox) + len(data) > OUTBOX_LIMIT:
                    self.dropped += 1
                    return
                self._outbox += data
                return
            try:
                n = self.sock.send(data, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                self._closed = True
                self._wake.notify()
                return
            if n < len(data):
                self._outbox += data[n:]
                self._wake.notify()

    def _writer(self) -> None:
        """Writes what did not fit into the socket at once (a slow or stopped client); while it
        writes, :meth:`put` queues behind it, so the order is kept."""
        while True:
            with self._lock:
                self._writing = False
                while not self._outbox and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                data = bytes(self._outbox)
                self._outbox.clear()
                self._writing = True
            try:
                self.sock.sendall(data)
            except OSError:
                with self._lock:
                    self._closed = True
                return

    def send_text(self, obj: dict) -> None:
        self.put(rw.ws_frame(rw.TEXT, json.dumps(obj).encode("utf-8"), mask=False))

    def encode(self, frames: list[tuple[int, bool, bytes, bytes]]) -> bytes:
        """The frames this client accepts, as one buffer (see :meth:`RelayServer.fan_out`)."""
        accept = self.filter
        if self.binary:
            return b"".join(ws for can_id, ext, ws, _p in frames if accept(can_id, ext))
        out = []
        for can_id, ext, _ws, payload in frames:
            if accept(can_id, ext):
                m = rw.message_of_binary(payload)
                out.append(rw.ws_frame(rw.TEXT, rw.json_message(m).encode(), mask=False))
        return b"".join(out)

    # ------------------------------------------------------------------ in
    def handshake(self) -> None:
        """The client's bus request (its filters), answered like the stock server."""
        while True:
            if not select.select([self.sock], [], [], 10.0)[0]:
                raise ConnectionError("client sent no bus request")
            data = self.sock.recv(rw.RECV_BYTES)
            if not data:
                raise ConnectionError("client closed before its bus request")
            frames = self._reader.feed(data)
            if frames:
                break
        opcode, payload = frames[0]
        event = json.loads(payload.decode("utf-8")) if opcode == rw.TEXT else None
        if not isinstance(event, dict) or event.get("type") != "bus_request":
            raise ConnectionError("client did not send a bus request")
        config = event.get("payload", {}).get("config", {}) or {}
        self.filter = _Filter(config.get("can_filters"))
        self.own = bool(config.get("receive_own_messages", False))
        info = f"ecoshift hub relay {self.server.channel}"
        self.put(rw.ws_frame(rw.TEXT, json.dumps({"type": "bus_response", "payload": {
            "channel_info": info}}).encode(), mask=False))  # fmt: skip
        for opcode, payload in frames[1:]:
            self._event(opcode, payload, [])

    def run(self) -> None:
        """Relay this client's frames until it closes (or the hub stops)."""
        writer = threading.Thread(target=self._writer, name="hub-writer", daemon=True)
        writer.start()
        try:
            while not self._closed:
                data = self.sock.recv(rw.RECV_BYTES)
                if not data:
                    break
                msgs: list[bytes] = []
                open_ = True
                for opcode, payload in self._reader.feed(data):
                    open_ = self._event(opcode, payload, msgs)
                    if not open_:
                        break
                if msgs:  # the frames before a close are delivered too
                    self.server.fan_out(self, msgs)
                if not open_:
                    return
        except OSError:
            pass
        finally:
            for stop in self._tasks.values():
                stop.set()
            with self._lock:
                self._closed = True
                self._wake.notify()

    def _event(self, opcode: int, payload: bytes, msgs: list[bytes]) -> bool:
        """One websocket message; CAN frames go to ``msgs`` as binary protocol payloads."""
        if opcode == rw.BINARY:
            if len(payload) >= rw.BINARY_HEADER and payload[0] == rw.BINARY_MESSAGE_TYPE:
                msgs.append(payload)
        elif opcode == rw.TEXT:
            try:
                event = json.loads(payload.decode("utf-8"))
                kind = event["type"]
                if kind == "message":
                    msgs.append(rw.payload_of(can.Message(**event["payload"])))
                elif kind == "periodic_start":
                    self._periodic_start(event["payload"])
                elif kind == "periodic_stop":
                    stop = self._tasks.pop(event["payload"], None)
                    if stop is not None:
                        stop.set()
            except (ValueError, KeyError, TypeError) as exc:
                self.send_text({"type": "error", "payload": str(exc)})
        elif opcode == rw.PING:
            self.put(rw.ws_frame(rw.PONG, payload, mask=False))
        elif opcode == rw.CLOSE:
            status = struct.unpack_from(">H", payload)[0] if len(payload) >= 2 else 1000
            self.terminate_with(status, "")
            return False
        return True

    def _periodic_start(self, p: dict) -> None:
        msg = can.Message(**p["msg"])
        old = self._tasks.pop(msg.arbitration_id, None)
        if old is not None:
            old.set()
        stop = threading.Event()
        self._tasks[msg.arbitration_id] = stop
        period, duration = float(p["period"]), p.get("duration")

        def loop() -> None:
            t0 = rw.now()
            while not stop.wait(period):
                if duration is not None and rw.now() - t0 > duration:
                    return
                self.server.fan_out(self, [rw.payload_of(msg)])

        threading.Thread(target=loop, name="hub-periodic", daemon=True).start()

    # ------------------------------------------------------------------ close
    def terminate_with(self, status: int, reason: str) -> None:
        payload = struct.pack(">H", status) + reason.encode("utf-8")
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._wake.notify()
            # never blocks (a client that stopped reading must not hold up the hub's stop), and
            # never cuts into frames still being written: then the bare shutdown says it
            if not self._outbox and not self._writing:
                try:
                    self.sock.send(rw.ws_frame(rw.CLOSE, payload, False), socket.MSG_DONTWAIT)
                except OSError:
                    pass
            try:
                self.sock.shutdown(socket.SHUT_WR)
            except OSError:
                pass

    def terminate(self, exc) -> None:
        """As ``can_remote``'s protocol: close with status 1011 and the reason."""
        self.terminate_with(1011, str(exc))


class RelayHandler(ClientRequestHandler):
    """python-can-remote's request handler (the trace web page too), with the relay."""

    def start_websocket(self) -> None:
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
        protocols = self.headers.get("Sec-WebSocket-Protocol", "can.json.v1")
        protocols = [p.strip() for p in protocols.split(",")]
        protocol = "can.binary+json.v1" if "can.binary+json.v1" in protocols else "can.json.v1"
        self.send_header("Sec-WebSocket-Protocol", protocol)
        self.end_headers()
        self.wfile.flush()
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.close_connection = True  # after the websocket, never another HTTP request
        client = RelayClient(self.server, WebSocket(None, protocol, sock=self.request))
        try:
            client.handshake()
        except (OSError, ValueError, ConnectionError) as exc:
            LOGGER.info("client refused: %s", exc)
            return
        self.server.add(client)
        try:
            client.run()
        finally:
            self.server.remove(client)


class RelayServer(ThreadingMixIn, HTTPServer):
    """A python-can-remote compatible hub: one bus shared by every connected client."""

    daemon_threads = True

    def __init__(self, host: str, port: int, channel: str) -> None:
        self.channel = channel
        self.clients: list[RelayClient] = []
        self._clients_lock = threading.Lock()
        HTTPServer.__init__(self, (host, port), RelayHandler)

    def add(self, client: RelayClient) -> None:
        with self._clients_lock:
            self.clients = [*self.clients, client]

    def remove(self, client: RelayClient) -> None:
        with self._clients_lock:
            self.clients = [c for c in self.clients if c is not client]

    def fan_out(self, source: RelayClient, payloads: list[bytes]) -> None:
        """Every other client (and the source when it asked for its own) gets the frames, each
        restamped with the hub's clock (as python-can's virtual bus stamps on send) and framed
        once for all of them; a client's filters pick its share."""
        frames = []
        for p in payloads:
            stamped = b"\x01" + rw.STAMP.pack(rw.now()) + p[9:]
            can_id, flags = rw.ID_FLAGS.unpack_from(p, 9)
            ext = bool(flags & rw.IS_EXTENDED_ID)
            frames.append((can_id, ext, rw.ws_frame(rw.BINARY, stamped, mask=False), stamped))
        for c in self.clients:  # a copy-on-write list: no lock while writing
            if c is source and not c.own:
                continue
            data = c.encode(frames)
            if data:
                c.put(data)
