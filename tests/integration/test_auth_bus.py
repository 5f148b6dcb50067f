"""Authenticated commands between real processes: a rogue node and a replayed log get nothing."""

from __future__ import annotations

import subprocess
import sys
import threading

import can
from closed_loop_helpers import cli, run_plant, start_controller, write_short_cycle

from controller.codec import Codec
from controller.secoc import write_key_file

PERIODS = "150"


def _rogue(url: str) -> subprocess.Popen:
    """A node speaking the controller's side of the protocol with valid counters and checksums
    (torque control and limit, XBR braking, shifts) but without the key."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_sim.scripted_controller", "-i", "remote", "-c", url,
         "--script", "pattern", "--repeat", "--idle-exit", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout.readline().strip() == "ready"
    return proc


def test_rogue_node_drives_an_unkeyed_plant_but_never_a_keyed_one(hub_url, tmp_path):
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    key = write_key_file(tmp_path / "k.key")
    rogue = _rogue(hub_url)
    open_plant = run_plant(
        hub_url, cycle, tmp_path / "open.json", "--wait-for-controller", "20",
        "--max-periods", PERIODS,
    )  # fmt: skip
    rogue.wait(20)
    # the rogue's frames are valid-looking: a plant without a key applies them
    assert open_plant["bus"]["override_periods"] > 100
    rogue = _rogue(hub_url)
    keyed = run_plant(
        hub_url, cycle, tmp_path / "keyed.json", "--wait-for-controller", "20",
        "--max-periods", PERIODS, "--key", str(key),
    )  # fmt: skip
    rogue.wait(20)
    bus = keyed["bus"]
    assert bus["periods"] == int(PERIODS)
    assert bus["override_periods"] == 0
    assert bus["commands"]["TSC1"] == {"missing": int(PERIODS)}
    assert bus["received"]["TSC1"] > 100  # it saw them, and held them back
    assert bus["auth"]["verified_groups"] == 0 and not bus["auth"]["applied"]
    assert bus["auth"]["unauthenticated"]["TSC1"] > 100


def _replayer(url: str, groups: list[list[can.Message]], done: threading.Event) -> None:
    """Answer each CCVS1 with the next logged group of controller frames (EcoStatus included)."""
    trigger = Codec.load()["CCVS1"].frame_id
    k = 0
    with can.Bus(interface="remote", channel=url) as bus:
        while not done.is_set() and k < len(groups):
            m = bus.recv(0.2)
            if m is not None and m.arbitration_id == trigger:
                for f in groups[k]:
                    bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data))
                k += 1


def test_replayed_command_log_is_refused(hub_url, tmp_path):
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    key = write_key_file(tmp_path / "k.key")
    log = tmp_path / "genuine.asc"
    ctl = start_controller(hub_url, "baseline", tmp_path / "ctl.json", "--key", str(key))
    genuine = run_plant(
        hub_url, cycle, tmp_path / "genuine.json", "--wait-for-controller", "30",
        "--max-periods", PERIODS, "--key", str(key), "--log", str(log),
    )  # fmt: skip
    ctl.wait(30)
    assert genuine["bus"]["override_periods"] > 100  # the log holds commands that worked
    assert genuine["bus"]["auth"]["verified_groups"] > 100
    # the controller's frames between consecutive triggers, as logged
    codec = Codec.load()
    trigger = codec["CCVS1"].frame_id
    groups: list[list[can.Message]] = []
    for m in can.LogReader(str(log)):
        if m.arbitration_id == trigger:
            groups.append([])
        elif groups and (m.arbitration_id & 0xFF) == 0x27:
            groups[-1].append(m)
    auth_id = codec["EcoAuth"].frame_id
    assert sum(1 for g in groups for m in g if m.arbitration_id == auth_id) > 100
    done = threading.Event()
    replay = threading.Thread(target=_replayer, args=(hub_url, groups, done), daemon=True)
    replay.start()
    try:
        replayed = run_plant(
            hub_url, cycle, tmp_path / "replayed.json", "--wait-for-controller", "20",
            "--max-periods", PERIODS, "--key", str(key),
        )  # fmt: skip
    finally:
        done.set()
        replay.join(5)
    bus = replayed["bus"]
    assert bus["controller"]["seen"]  # the replayed EcoStatus made it wait for each answer
    assert bus["override_periods"] == 0
    assert bus["auth"]["verified_groups"] == 0
    assert bus["auth"]["refused"].get("stale", 0) > 100


def test_cli_refuses_a_bad_key_file_in_one_line(tmp_path):
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    r = subprocess.run(
        cli("plant", "--cycle", "hudds", "--key", str(bad)), capture_output=True, text=True
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "bad.key: the key must be 32 hex digits" in r.stderr
