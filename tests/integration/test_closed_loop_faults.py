"""Plant and controller as separate processes over a hub: a killed controller, a stopped plant,
a flood of foreign frames, a lost bus."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from closed_loop_helpers import (
    cli,
    metrics,
    start_controller,
    start_plant,
    wait_for_controlled_periods,
    wait_until_listening,
    write_short_cycle,
    write_trapezoid_cycle,
)

from controller.codec import Codec

sys.path.insert(0, str(Path(__file__).parents[1] / "controller"))


def test_killed_controller_plant_falls_back_and_completes(hub_url, tmp_path):
    # 45 s in real time: 5 s idle, accelerate 15 s, cruise 12 s, brake 10 s, 3 s idle
    cycle = str(write_trapezoid_cycle(tmp_path / "short45.csv", 5, 15, 12, 10, 3, 14.0))
    ctl = start_controller(hub_url, "baseline", tmp_path / "ctl.json")
    plant = subprocess.Popen(
        cli(
            "plant",
            "-i",
            "remote",
            "-c",
            hub_url,
            "--cycle",
            cycle,
            "--json",
            str(tmp_path / "p.json"),
            "--wait-for-controller",
            "30",
            "--realtime",
            "--no-progress",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # kill once the controller has been in torque control for 80 plant periods, counted on the
    # bus rather than slept for: start-up time differs from machine to machine
    periods = wait_for_controlled_periods(hub_url, 80, plant)
    assert periods == 80, f"the controller drove for {periods} periods only"
    ctl.send_signal(signal.SIGKILL)
    ctl.wait(10)
    out, err = plant.communicate(timeout=120)
    assert plant.returncode == 0, out + err
    p = json.loads((tmp_path / "p.json").read_text())
    m = metrics(p)
    assert m["collisions"] == 0
    bus = p["bus"]
    assert bus["override_periods"] >= 70  # the controller drove for a while (80 periods seen)
    assert bus["fallback_periods"] > 200  # then the plant's own baseline took over


@pytest.mark.parametrize("watchdog", [None, 1.0], ids=["default", "watchdog-1s"])
def test_stopped_plant_controller_hands_back_within_one_cycle(hub_url, tmp_path, watchdog):
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    with can.Bus(interface="remote", channel=hub_url) as spy:
        plant = subprocess.Popen(
            cli(
                "plant",
                "-i",
                "remote",
                "-c",
                hub_url,
                "--cycle",
                cycle,
                "--realtime",
                "--no-progress",
                "--wait-for-controller",
                "30",
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        wait_until_listening(plant, hub_url)  # --idle-exit counts from the controller start-up
        extra = () if watchdog is None else ("--watchdog", str(watchdog))
        ctl = start_controller(
            hub_url, "baseline", tmp_path / "ctl.json", "--idle-exit", "8", *extra
        )
        codec = Codec.load()
        tsc1_id = codec["TSC1"].frame_id
        t_end = time.monotonic() + 30
        active_seen = False
        while time.monotonic() < t_end:  # wait until the controller is in torque control
            m = spy.recv(0.5)
            if m is not None and m.arbitration_id == tsc1_id and (m.data[0] & 0x3) == 2:
                active_seen = True
                break
        assert active_seen
        plant.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        plant.wait(10)
        handback_at = None
        while time.monotonic() - t_kill < 3:
            m = spy.recv(0.2)
            if m is not None and m.arbitration_id == tsc1_id and (m.data[0] & 0x3) == 0:
                handback_at = time.monotonic() - t_kill
                break
    out, err = ctl.communicate(timeout=30)
    assert handback_at is not None, out + err
    # stale after the watchdog (default 3 periods, 0.3 s), handed back on the next control
    # tick: within the watchdog + one period (+ one for the spy), never before the watchdog
    limit = 0.3 if watchdog is None else watchdog
    assert (limit - 0.1 if watchdog else 0.0) < handback_at < limit + 0.1 + 0.1
    assert ctl.returncode == 0


FLOOD = """
import os, random, sys, time
import can
os.nice(10)  # the flood comes from another node: on this rig it only shares our two cores
bus = can.Bus(interface="remote", channel=sys.argv[1])
rng = random.Random(3)
t_end = time.monotonic() + float(sys.argv[2])
n = 0
while time.monotonic() < t_end:
    for _ in range(30):  # ~3000 frames/s of unrelated traffic, J1939 priority 0..7
        can_id = rng.randrange(1 << 29)
        if (can_id & 0xFF) in (0x00, 0x03, 0x0B, 0x17, 0x27):
            can_id ^= 0x40
        bus.send(can.Message(arbitration_id=can_id, data=rng.randbytes(8), is_extended_id=True))
        n += 1
    time.sleep(0.01)
print(n)
bus.shutdown()
"""


def test_flood_of_unrelated_ids_does_not_break_the_cycle_deadline(hub_url, tmp_path):
    from closed_loop_helpers import write_tiny_cycle

    cycle = str(write_tiny_cycle(tmp_path / "tiny.csv"))
    # the plant listens first: --idle-exit also counts from the controller's start-up
    plant_proc = start_plant(
        hub_url, cycle, tmp_path / "plant.json", "--wait-for-controller", "30", "--realtime"
    )
    ctl = start_controller(hub_url, "baseline", tmp_path / "ctl.json", "--idle-exit", "8")
    flood = subprocess.Popen(
        [sys.executable, "-c", FLOOD, hub_url, "24"], stdout=subprocess.PIPE, text=True
    )
    p_out, p_err = plant_proc.communicate(timeout=300)
    assert plant_proc.returncode == 0, p_out + p_err
    plant = json.loads((tmp_path / "plant.json").read_text())
    out, err = ctl.communicate(timeout=60)
    flooded = int(flood.communicate(timeout=60)[0].strip())
    assert ctl.returncode == 0, out + err
    summary = json.loads((tmp_path / "ctl.json").read_text())
    bus = plant["bus"]
    assert summary["watchdog_handbacks"] <= 1  # the one when the plant stops at the end
    assert summary["watchdog_handbacks_mid_run"] == 0
    # the filters keep the flood out of the controller: it receives only what the plant sent
    # (the hub applies the acceptance filters before the frames cross the websocket)
    assert 0 < summary["frames"]["received"] <= bus["frames_sent"]
    assert summary["codec"]["unknown_ids"] == {}
    # the deadline is the 100 ms control period; the controller's own work stays far below it
    assert summary["latency_us"]["p99"] < 100_000
    assert summary["cpu_us"]["p99"] < 20_000
    # every trigger got its cycle, but for the plant's first periods: the plant starts first
    # (the controller's --idle-exit counts from its start-up), so its first triggers can pass
    # before the controller subscribes (measured: 11 of 212 under pytest -n 2)
    assert summary["cycles"] >= 0.9 * bus["sent"]["CCVS1"]
    # after the eco switch (1.5 s) and the 1 s healthy entry period the controller kept control
    assert bus["override_periods"] >= bus["periods"] - 40
    assert metrics(plant)["collisions"] == 0
    assert flooded > 20 * 1500  # the flood really ran, at over 1500 frames/s


def test_bus_loss_hands_back_and_exits_non_zero_with_flushed_summary(tmp_path):
    from hub_process import start_hub_process, stop_process

    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    hub, url = start_hub_process()
    try:
        ctl = start_controller(
            url, "baseline", tmp_path / "ctl.json", "--log", str(tmp_path / "c.log")
        )
        plant = subprocess.Popen(
            cli(
                "plant",
                "-i",
                "remote",
                "-c",
                url,
                "--cycle",
                cycle,
                "--realtime",
                "--no-progress",
                "--wait-for-controller",
                "30",
                "--json",
                str(tmp_path / "p.json"),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        periods = wait_for_controlled_periods(url, 20, plant)
    finally:
        stop_process(hub)  # the bus goes away mid-drive
    assert periods == 20, f"the controller drove for {periods} periods only"
    out, err = ctl.communicate(timeout=60)
    plant.communicate(timeout=60)
    assert ctl.returncode == 3, out + err
    assert "handing back" in err or "bus failure" in err
    summary = json.loads((tmp_path / "ctl.json").read_text())
    assert summary["exit_code"] == 3 and summary["cycles"] > 10
    assert (tmp_path / "c.log").stat().st_size > 0  # the log was flushed
    assert plant.returncode == 1
