"""Opening the bus: python-can configuration, our default, and errors that say what to run."""

from __future__ import annotations

import pytest

from controller.bus import (
    BusError,
    BusUnavailableError,
    open_bus,
    resolve_config,
    socketcan_available,
)
from controller.hub import Hub


@pytest.fixture
def no_can_env(monkeypatch, tmp_path):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc


def test_default_is_socketcan_vcan0(no_can_env):
    cfg = resolve_config()
    assert (cfg.interface, cfg.channel) == ("socketcan", "vcan0")


def test_python_can_environment_is_honoured(no_can_env, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench7")
    cfg = resolve_config()
    assert (cfg.interface, cfg.channel) == ("virtual", "bench7")


def test_flags_override_python_can_configuration(no_can_env, monkeypatch, tmp_path):
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = fromfile\n")
    assert resolve_config().channel == "fromfile"
    monkeypatch.setenv("CAN_CHANNEL", "fromenv")
    cfg = resolve_config(interface="remote", channel="ws://127.0.0.1:1/", bitrate=250000)
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("remote", "ws://127.0.0.1:1/", 250000)


def test_missing_vcan_says_what_to_run(no_can_env):
    ok, _ = socketcan_available("ecoshift_none0")
    with pytest.raises(BusUnavailableError) as err:
        open_bus("socketcan", "ecoshift_none0")
    text = str(err.value)
    assert "ip link add dev vcan0 type vcan" in text and "ecoshift hub" in text
    assert not ok


def test_unreachable_hub_is_one_clear_error():
    with Hub(port=0) as hub:
        url = hub.url
    with pytest.raises(BusUnavailableError, match=r"cannot reach the CAN hub at ws://127\.0\.0\.1"):
        open_bus("remote", url)


def test_transport_errors_map_to_bus_error():
    import time

    hub = Hub(port=0).start()
    port = open_bus("remote", hub.url)
    deadline = time.monotonic() + 5
    while not hub._server.clients and time.monotonic() < deadline:
        time.sleep(0.01)  # the hub registers a client just after answering its bus request
    hub.stop()
    with pytest.raises(BusError):
        for _ in range(50):  # the closed socket surfaces on send or receive
            port.send_frame(0x18FEF100, bytes(8))
            port.recv(0.05)
    port.shutdown()


def test_hub_binds_to_loopback_only():
    with Hub(port=0) as hub:
        assert hub._server.server_address[0] == "127.0.0.1"
        assert hub.url.startswith("ws://127.0.0.1:")


SOCKETCAN_OK, SOCKETCAN_WHY = socketcan_available("vcan0")


@pytest.mark.skipif(not SOCKETCAN_OK, reason=f"SocketCAN unavailable: {SOCKETCAN_WHY}")
def test_socketcan_vcan0_exchange():
    with open_bus("socketcan", "vcan0") as a, open_bus("socketcan", "vcan0") as b:
        a.send_frame(0x18FEF100, bytes(range(8)))
        msg = b.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x18FEF100 and msg.is_extended_id
