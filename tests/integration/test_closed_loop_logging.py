"""Plant and controller as separate processes over a hub: behaviour frames, a refused policy,
logging and replay."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
from closed_loop_helpers import (
    metrics,
    run_plant,
    start_controller,
    write_short_cycle,
)
from hub_process import start_hub_process, stop_can_logger, stop_process

from controller.codec import Codec

sys.path.insert(0, str(Path(__file__).parents[1] / "controller"))
from policy_factory import write_policy


def test_onnx_policy_closed_loop_with_exploration_publishes_behaviour_frames(hub_url, tmp_path):
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    policy = write_policy(tmp_path / "tiny.onnx", hold_bias=3.0)
    ctl = start_controller(hub_url, str(policy), tmp_path / "ctl.json", "--explore", "--seed", "1")
    log = tmp_path / "run.blf"
    plant = run_plant(
        hub_url, cycle, tmp_path / "plant.json", "--wait-for-controller", "30", "--log", str(log)
    )
    out, err = ctl.communicate(timeout=60)
    assert ctl.returncode == 0, out + err
    m = metrics(plant)
    assert m["collisions"] == 0  # an untrained actor barely drives, but never hits the lead
    summary = json.loads((tmp_path / "ctl.json").read_text())
    codec = Codec.load()
    names = [codec.lookup(msg.arbitration_id) for msg in can.LogReader(str(log))]
    counts = {
        n: sum(1 for x in names if x is not None and x.name == n)
        for n in ("EcoBhvTorque", "EcoBhvGear", "CCVS1")
    }
    assert counts["EcoBhvTorque"] == counts["EcoBhvGear"] >= summary["modes"].get("ACTIVE", 0) > 400
    assert counts["CCVS1"] >= summary["cycles"]


def test_refused_policy_keeps_the_controller_passive(hub_url, tmp_path):
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    policy = write_policy(tmp_path / "tiny.onnx")
    data = bytearray(policy.read_bytes())
    data[100] ^= 0xFF
    policy.write_bytes(bytes(data))
    ctl = start_controller(hub_url, str(policy), tmp_path / "ctl.json", "--passive-on-refusal")
    plant = run_plant(hub_url, cycle, tmp_path / "plant.json", "--wait-for-controller", "30")
    out, err = ctl.communicate(timeout=60)
    assert "policy refused" in err and "does not match the manifest" in err
    assert "controller: PASSIVE (refused " in out and "baseline" not in out.splitlines()[0]
    summary = json.loads((tmp_path / "ctl.json").read_text())
    assert "ACTIVE" not in summary["modes"]
    assert summary["controller"].startswith("PASSIVE (refused ")
    assert plant["bus"]["override_periods"] == 0
    assert metrics(plant)["collisions"] == 0


def test_can_logger_records_and_can_player_replays_into_the_controller(tmp_path):
    hub, hub_url = start_hub_process()
    try:
        _record_and_replay(hub, hub_url, tmp_path)
    finally:
        stop_process(hub)


def _record_and_replay(hub, hub_url: str, tmp_path) -> None:
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    log = tmp_path / "bus.log"
    logger = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "remote", "-c", hub_url, "-f", str(log)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    # python-can's logger must be subscribed before the drive starts: it prints this line
    # once its bus is open
    lines = [logger.stdout.readline() for _ in range(2)]
    assert lines[1].startswith("Can Logger (Started on"), lines
    ctl = start_controller(hub_url, "baseline", tmp_path / "ctl.json")
    run_plant(hub_url, cycle, tmp_path / "plant.json", "--wait-for-controller", "30")
    ctl.communicate(timeout=60)
    stop_can_logger(logger, hub)
    frames = list(can.LogReader(str(log)))
    assert len(frames) > 600 * 10
    # replay the recorded plant frames into a fresh controller (on a fresh hub) at recorded timing
    hub2, url2 = start_hub_process()
    try:
        # --idle-exit counts from start-up too: leave room for can.player's start-up
        ctl2 = start_controller(url2, "baseline", tmp_path / "ctl2.json", "--idle-exit", "10")
        status_id = Codec.load()["EcoStatus"].frame_id
        with can.Bus(interface="remote", channel=url2) as spy:  # wait until it listens
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                m = spy.recv(0.5)
                if m is not None and m.arbitration_id == status_id:
                    break
        player = subprocess.run(
            [
                sys.executable,
                "-m",
                "can.player",
                "-i",
                "remote",
                "-c",
                url2,
                "--ignore-timestamps",
                str(log),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert player.returncode == 0, player.stderr
        out, err = ctl2.communicate(timeout=60)
    finally:
        stop_process(hub2)
    assert ctl2.returncode == 0, out + err
    s2 = json.loads((tmp_path / "ctl2.json").read_text())
    ccvs1 = Codec.load()["CCVS1"].frame_id
    triggers = sum(1 for m in frames if m.arbitration_id == ccvs1)
    assert triggers >= 600
    assert s2["cycles"] >= 0.99 * triggers  # every replayed trigger ran a control cycle
    # the replay also carries the first controller's frames: our address on a frame we did not
    # send is an address conflict, latched as FAULT
    assert s2["foreign_sa_frames"] > 0
    assert s2["modes"].get("FAULT", 0) > 0 and "ACTIVE" not in s2["modes"]
