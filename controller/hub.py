"""``ecoshift hub``: a python-can-remote compatible hub that hosts one CAN bus on 127.0.0.1.

For machines without kernel CAN. Every client that connects (``-i remote -c ws://127.0.0.1:N/``)
shares the hub's bus, so separate processes see each other's frames as on a vcan. The relay
(:mod:`controller.hub_relay`) forwards each client's frames to the others directly, one write
per client per read; ``--stock`` runs python-can-remote's own server (a virtual bus per client).
The hub binds to 127.0.0.1 only: a CAN bus that commands an engine is never exposed on a
network interface.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading

HOST = "127.0.0.1"
DEFAULT_PORT = 54701


class Hub:
    """A running hub (background thread). ``url`` is what clients pass as ``-c``."""

    def __init__(self, port: int = 0, channel: str = "ecoshift", *, stock: bool = False):
        if stock:
            from can_remote.server import RemoteServer

            # interface= (not the CLI's deprecated bustype=) forces every client onto the
            # hub's virtual bus whatever it asks for.
            self._server = RemoteServer(
                host=HOST, port=port, interface="virtual", channel=f"ecoshift-hub-{channel}"
            )
        else:
            from controller.hub_relay import RelayServer

            self._server = RelayServer(HOST, port, f"ecoshift-hub-{channel}")
        self.port = self._server.server_address[1]
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}/"

    def start(self) -> Hub:
        self._thread = threading.Thread(
            target=self._server.serve_forever, name="can-hub", daemon=True
        )
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def stop(self) -> None:
        """Stop serving and close every client connection (clients then see the bus go away)."""
        for client in list(self._server.clients):
            try:
                client.terminate("hub stopped")
            except OSError:
                pass  # that client's socket is already gone
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(5)

    def __enter__(self) -> Hub:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _port(text: str) -> int:
    """argparse type: a TCP port number, 0 (any free port) to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port number (0-65535)")
    return port


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="ecoshift hub",
        description="Host a virtual CAN bus on 127.0.0.1 for processes on this machine "
        "(python-can-remote). Clients use: -i remote -c ws://127.0.0.1:PORT/",
    )
    parser.add_argument(
        "--port",
        type=_port,
        default=DEFAULT_PORT,
        help=f"TCP port (default {DEFAULT_PORT}; 0 = any free)",
    )
    parser.add_argument(
        "--stock",
        action="store_true",
        help="python-can-remote's own server (a virtual bus per client, one write per frame) "
        "instead of the relay (controller/hub_relay.py); for comparisons",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log client connections")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    try:
        hub = Hub(port=args.port, stock=args.stock)
    except OSError as exc:
        print(f"ecoshift hub: cannot listen on {HOST}:{args.port}: {exc}", file=sys.stderr)
        return 1
    # The first line is machine-readable: tests and scripts read the URL from it.
    print(f"hub listening on {hub.url}", flush=True)
    print(f"clients: -i remote -c {hub.url}", flush=True)
    try:
        hub.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
