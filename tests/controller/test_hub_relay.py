"""The hub's relay with real python-can-remote clients: grouped sends, filters, order, and
interoperation with the stock client and the stock server (same wire protocol)."""

from __future__ import annotations

import time

import can
import pytest

from controller.bus import open_bus
from controller.hub import Hub

OWN = {"can_id": 0x27, "can_mask": 0xFF, "extended": True}


PROBE = 0x18FFFE27


def _group(n: int) -> list[can.Message]:
    return [can.Message(arbitration_id=0x18FF0027 | i << 8, data=bytes([i] * 8)) for i in range(n)]


def _subscribed(tx, *clients) -> None:
    """Wait until the hub delivers to every client. A client is served from when the hub has
    read its bus request, a moment after its connection opened (longer on a loaded host):
    probes go out until each client has one, then every client is drained of them."""
    deadline = time.monotonic() + 20
    waiting = list(clients)
    while waiting:
        assert time.monotonic() < deadline, "a client never received the hub's frames"
        tx.send(can.Message(arbitration_id=PROBE, data=b"probe"))
        waiting = [c for c in waiting if not _got_probe(c, 0.2)]
    for c in clients:
        while _got_probe(c, 0.3):
            pass


def _got_probe(bus, timeout: float) -> bool:
    m = bus.recv(timeout)
    assert m is None or m.arbitration_id == PROBE, m
    return m is not None


@pytest.mark.parametrize("stock", [False, True], ids=["relay", "stock"])
def test_group_arrives_in_order_filtered_and_readable_by_the_stock_client(stock):
    with (
        Hub(port=0, stock=stock) as hub,
        open_bus("remote", hub.url) as tx,
        open_bus("remote", hub.url, can_filters=[OWN]) as rx,
        can.Bus(interface="remote", channel=hub.url) as raw,
    ):
        _subscribed(tx, rx, raw)
        foreign = can.Message(arbitration_id=0x18FF0011, data=b"x")
        tx.send_group([*_group(20), foreign])
        got = [rx.recv(2.0) for _ in range(20)]
        assert [m.arbitration_id for m in got] == [0x18FF0027 | i << 8 for i in range(20)]
        assert [bytes(m.data) for m in got] == [bytes([i] * 8) for i in range(20)]
        assert all(m.is_extended_id for m in got)
        assert rx.recv(0.2) is None  # the foreign SA did not pass the filter
        seen = [raw.recv(2.0) for _ in range(21)]  # the unfiltered stock client sees all
        assert [m.arbitration_id for m in seen][-1] == 0x18FF0011
        raw.send(can.Message(arbitration_id=0x0CFE6C27, data=b"12345678"))
        m = tx.recv(2.0)
        assert m is not None and m.arbitration_id == 0x0CFE6C27 and bytes(m.data) == b"12345678"
        assert tx.recv(0.1) is None  # no echo of its own frames


def test_a_client_that_never_reads_does_not_hold_up_the_bus():
    with (
        Hub(port=0) as hub,
        open_bus("remote", hub.url) as tx,
        open_bus("remote", hub.url) as rx,
        open_bus("remote", hub.url) as _idle,  # connected, never reads
    ):
        for k in range(400):  # ~2.5 MB for the idle client: more than its socket buffers
            tx.send_group([can.Message(arbitration_id=0x18FF0027, data=bytes(8))] * 250)
            for _ in range(250):
                assert rx.recv(5.0) is not None, k
