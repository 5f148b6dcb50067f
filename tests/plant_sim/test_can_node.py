"""``ecoshift plant`` over a real hub process: agreement with the in-process run, the lockstep
handshake, command semantics, logs that cantools decodes, bad frames, bus failure."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import can
import cantools
import numpy as np
import pytest
from can_node_helpers import entry, finish, run_node, start_scripted, write_cycle
from hub_process import start_hub_process, stop_process

from controller.codec import Codec
from controller.layout import default_dbc_path
from controller.tp import BamReassembler
from plant_sim.can_node import PRESENCE_PERIODS, QUIET_S, TRACE_FIELDS
from plant_sim.cycles import load_cycle
from plant_sim.evaluate import evaluate
from plant_sim.frames import (
    REFERENCE_TORQUE_NM,
    SensorEncoder,
    actuator_command,
    interpret_tc1,
    interpret_tsc1,
    interpret_xbr,
)
from plant_sim.metrics import JSON_KEYS
from plant_sim.params import PlantParams
from plant_sim.scripted_controller import CommandEncoder, gaps_commands
from plant_sim.vehicle import SingleVehiclePlant

#: Metrics compared with the in-process evaluation (all of evaluate's keys).
COMPARED = JSON_KEYS


def _in_process(cycle) -> dict:
    (res,) = evaluate("baseline", [str(cycle)], PlantParams())
    return res.metrics.to_json_dict()


def _rel_dev(a: float, b: float) -> float:
    return 0.0 if a == b else abs(a - b) / max(abs(b), 1e-12)


def test_hudds_lockstep_own_baseline_matches_in_process_evaluate(hub_url, tmp_path, capsys):
    rc, doc = run_node(hub_url, "hudds", tmp_path / "plant.json")
    assert rc == 0
    bus_m = entry(doc)
    ref = _in_process("hudds")
    devs = {k: _rel_dev(bus_m[k], ref[k]) for k in COMPARED}
    with capsys.disabled():
        worst = max(devs, key=devs.get)
        print(f"\nhudds lockstep vs in-process: max relative deviation {devs[worst]:.2e} ({worst})")
    assert max(devs.values()) <= 0.01, devs
    assert bus_m["collisions"] == 0 and bus_m["duration_s"] == pytest.approx(1060.0)
    # shape: evaluate's keys plus the bus section
    assert doc["controller"] == "baseline" and doc["control_period_s"] == 0.1
    assert set(JSON_KEYS) <= set(bus_m) and "operating_points" in bus_m
    bus = doc["bus"]
    assert bus["periods"] == bus["fallback_periods"] == 10600
    assert bus["override_periods"] == bus["passive_periods"] == bus["controller_timeouts"] == 0
    assert bus["controller"]["seen"] is False and bus["completed"] is True
    assert bus["sent"]["CCVS1"] == bus["sent"]["EEC1"] == 10600
    assert bus["sent"]["EEC3"] == 10600 * 0.1 / 0.25  # 250 ms of sim time
    assert bus["sent"]["EC1"] == 1060 / 5 and bus["sent"]["TP_DT"] == 6 * bus["sent"]["EC1"]
    assert bus["real_time_factor"] == pytest.approx(1060.0 / bus["wall_time_s"])
    out = capsys.readouterr().out
    assert "hudds" in out and "fallback (plant baseline) 10600" in out


def test_no_controller_means_no_waiting(hub_url, tmp_path):
    cycle = write_cycle(tmp_path / "c.csv", [(0, 0), (10, 6), (30, 6)])
    rc, doc = run_node(hub_url, cycle, tmp_path / "p.json", "--command-timeout", "2.0")
    assert rc == 0
    bus = doc["bus"]
    assert bus["periods"] == 300
    # one wait for a controller would take 2 s: the whole run is faster than a single one
    assert bus["wall_time_s"] < 2.0
    assert bus["wait_time_s"] == 0.0 and bus["controller_timeouts"] == 0


def _replay(cycle, n: int, offset: int) -> dict[str, np.ndarray]:
    """The gaps script applied in process with the contract's semantics (no bus)."""
    codec = Codec.load()
    plant = SingleVehiclePlant(load_cycle(str(cycle)))
    sensor = SensorEncoder(codec, plant.model.engine_map)
    answers = CommandEncoder(codec)
    out = plant.reset(None)
    next_eec3, fric = 0.0, 0.0
    cols = {k: [] for k in ("speed_mps", "engine_request_nm", "brake_torque_nm", "gear")}
    for p in range(n):
        if out.time_s + 1e-9 >= next_eec3:  # EEC3 schedule: every 250 ms of sim time
            fric = sensor.friction_nm_of_pct(
                sensor.friction_pct_on_bus(out.nominal_friction_torque_nm)
            )
            while next_eec3 <= out.time_s + 1e-9:
                next_eec3 += 0.25
        got = {
            name: codec.decode(codec[name].frame_id, data)
            for name, data in answers.answer(gaps_commands(p + offset))
        }
        cmd = actuator_command(
            interpret_tsc1(got["TSC1"]) if "TSC1" in got else None,
            interpret_xbr(got["XBR"]) if "XBR" in got else None,
            interpret_tc1(got["TC1"]) if "TC1" in got else None,
            drivers_demand_nm=out.drivers_demand_engine_torque_nm,
            friction_nm_bus=fric,
            encoder=sensor,
        )
        out = plant.step(cmd)
        cols["speed_mps"].append(out.wheel_speed_mps)
        cols["engine_request_nm"].append(out.engine_torque_request_nm)
        cols["brake_torque_nm"].append(out.brake_torque_nm)
        cols["gear"].append(out.current_gear)
    return {k: np.asarray(v, np.float64) for k, v in cols.items()}


def test_scripted_commands_follow_the_contract_and_the_log_decodes(hub_url, tmp_path):
    cycle = write_cycle(tmp_path / "c.csv", [(0, 0), (8, 7), (12, 7), (16, 3)])
    ctl = start_scripted(hub_url, "--script", "gaps", "--idle-exit", "1")
    log, trace = tmp_path / "run.blf", tmp_path / "trace.npz"
    rc, doc = run_node(
        hub_url, cycle, tmp_path / "p.json",
        "--wait-for-controller", "20", "--log", str(log), "--trace", str(trace),
    )  # fmt: skip
    triggers = finish(ctl)
    assert rc == 0
    bus = doc["bus"]
    n = bus["periods"]
    assert n == 160 and bus["startup_bursts"] == 1 and bus["controller_timeouts"] == 0
    assert f"triggers {n} " in triggers  # one per period: start-up bursts carry no trigger
    assert doc["controller"] == "bus:policy_id=0x5C121ED0"
    # per-period classification, straight from the script (trigger k = period)
    ks = np.arange(0, n)
    gaps = int(np.sum((ks >= 5) & (ks % 30 >= 25) & (ks % 30 < 28)))
    assert gaps > 0 and bus["fallback_periods"] == gaps
    assert bus["commands"]["TSC1"]["missing"] == bus["commands"]["TC1"]["missing"] == gaps
    assert bus["passive_periods"] == int(np.sum(ks < 5))
    assert bus["override_periods"] == n - gaps - int(np.sum(ks < 5))
    assert bus["commands"]["TSC1"]["limit"] == int(
        np.sum((ks >= 5) & (ks % 30 >= 10) & (ks % 30 < 14))
    )
    assert bus["commands"]["XBR"]["brake"] == int(
        np.sum((ks >= 5) & (ks % 30 >= 16) & (ks % 30 < 23))
    )
    # the same commands applied in process give the same trajectory, exactly
    tr = np.load(trace)
    assert set(TRACE_FIELDS) == set(tr.files)
    ref = _replay(cycle, n, offset=0)
    for name, col in ref.items():
        np.testing.assert_array_equal(tr[name], col, err_msg=name)
    assert np.sum(tr["shift_overridden"]) > 0  # some requests were infeasible

    # the log: every frame sent and received, stamped like a real-time recording, decodable
    msgs = list(can.LogReader(str(log)))
    assert len(msgs) == bus["frames_logged"] == bus["frames_sent"] + bus["frames_received"]
    stamps = np.array([m.timestamp for m in msgs])
    assert np.all(np.diff(stamps) >= 0)
    assert stamps[-1] - stamps[0] == pytest.approx((n - 1) * 0.1, abs=0.05)
    assert abs(stamps[0] - time.time()) < 600  # wall-clock based
    db = cantools.database.load_file(str(default_dbc_path()))
    codec = Codec.load()
    tp = BamReassembler()
    ccvs1_kph, ec1 = [], []
    for m in msgs:
        decoded = db.decode_message(m.arbitration_id, m.data)  # every frame decodes
        name = codec.lookup(m.arbitration_id).name
        if name == "CCVS1":
            ccvs1_kph.append(decoded["WheelBasedVehicleSpeed"])
        if name in ("TP_CM", "TP_DT"):
            done = tp.feed(m.arbitration_id, bytes(m.data), m.timestamp)
            if done is not None:
                ec1.append(db.decode_message(codec["EC1"].frame_id, done[2]))
    assert len(ccvs1_kph) == n and ec1 and ec1[0]["EngReferenceTorque"] == REFERENCE_TORQUE_NM
    # CCVS1 of period p carries the state after period p - 1
    np.testing.assert_allclose(ccvs1_kph[1:], tr["speed_mps"][:-1] * 3.6, atol=1 / 256)


def test_a_controller_that_dies_costs_at_most_its_presence_window(hub_url, tmp_path):
    cycle = write_cycle(tmp_path / "c.csv", [(0, 0), (10, 5), (20, 5)])
    ctl = start_scripted(hub_url, "--script", "pattern", "--max-triggers", "30")
    rc, doc = run_node(
        hub_url, cycle, tmp_path / "p.json", "--wait-for-controller", "20",
        "--command-timeout", "0.3",
    )  # fmt: skip
    finish(ctl)
    assert rc == 0
    bus = doc["bus"]
    assert bus["completed"] and bus["periods"] == 200
    assert bus["controller_timeouts"] == PRESENCE_PERIODS
    assert bus["fallback_periods"] == 200 - 30  # 30 answers: periods 0-29
    assert bus["wait_time_s"] < PRESENCE_PERIODS * (0.3 + QUIET_S) + 0.5
    assert entry(doc)["collisions"] == 0


def test_bad_frames_are_counted_and_never_applied(hub_url, tmp_path):
    cycle = write_cycle(tmp_path / "c.csv", [(0, 0), (5, 4), (10, 4)])
    ctl = start_scripted(hub_url, "--script", "echo", "--garbage-at", "5", "--idle-exit", "1")
    log = tmp_path / "run.asc"
    rc, doc = run_node(
        hub_url, cycle, tmp_path / "p.json", "--wait-for-controller", "20", "--log", str(log)
    )
    finish(ctl)
    assert rc == 0
    rej = doc["bus"]["rejected"]
    assert rej["bad_checksum"] == {"TSC1": 1} and rej["bad_counter"] == {"TSC1": 1}
    assert rej["bad_length"] == {"XBR": 1}
    assert rej["foreign_plant_address"] == {"EEC1": 1}
    assert rej["unknown_ids"] == {"0x18FF9927": 1, "0x18FECA42": 1, "0x00000123": 1}
    # the corrupted 100 % torque request was not applied: the drive is the plant's baseline
    assert doc["bus"]["override_periods"] == 0 and doc["bus"]["fallback_periods"] == 0
    ref = _in_process(cycle)
    for k in COMPARED:
        assert entry(doc)[k] == pytest.approx(ref[k], rel=1e-9), k
    logged = {m.arbitration_id for m in can.LogReader(str(log))}
    assert {0x18FF9927, 0x18FECA42, 0x123, 0x0CF00400} <= logged


def test_bus_failure_exits_nonzero_with_flushed_log_and_json(tmp_path):
    hub, url = start_hub_process()
    log, out = tmp_path / "run.blf", tmp_path / "p.json"
    try:
        plant = subprocess.Popen(
            [sys.executable, "-m", "plant_sim.can_node", "-i", "remote", "-c", url,
             "--cycle", "ftp_hudds", "--log", str(log), "--json", str(out), "--no-progress"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        assert plant.stdout.readline().startswith("ecoshift plant: bus remote:")
        # let it drive a little: wait for its speed frames (its set-up follows the bus line)
        watcher = can.Bus(interface="remote", channel=url)
        try:
            seen, deadline = 0, time.monotonic() + 120
            while seen < 5 and time.monotonic() < deadline:
                msg = watcher.recv(1.0)
                if msg is not None and (msg.arbitration_id >> 8) & 0xFFFF == 0xFEF1:
                    seen += 1
            assert seen >= 5, "the plant drove no periods within 120 s"
        finally:
            watcher.shutdown()
    finally:
        stop_process(hub)
    stdout, stderr = plant.communicate(timeout=60)
    assert plant.returncode == 1, stdout + stderr
    lines = [ln for ln in stderr.strip().splitlines() if ": warning: no --key" not in ln]
    assert len(lines) == 1 and lines[0].startswith("ecoshift plant: bus failed after ")
    doc = json.loads(out.read_text())
    bus = doc["bus"]
    assert bus["completed"] is False and bus["error"] and bus["periods"] > 0
    assert entry(doc)["duration_s"] == pytest.approx(bus["periods"] * 0.1)
    assert sum(1 for _ in can.LogReader(str(log))) == bus["frames_logged"] > 0
    assert "INCOMPLETE" in stdout


def test_usage_errors_name_what_is_wrong(tmp_path, capsys):
    from plant_sim.can_node import main

    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_mps\n0,0\n1,fast\n")
    assert main(["-i", "remote", "-c", "ws://127.0.0.1:1/", "--cycle", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "line 3" in err
    cycle = write_cycle(tmp_path / "c.csv", [(0, 0), (5, 1)])
    args = ["-i", "remote", "-c", "ws://127.0.0.1:1/", "--cycle", str(cycle)]
    assert main([*args, "--log", str(tmp_path / "x.unknownsuffix")]) == 2
    assert "x.unknownsuffix" in capsys.readouterr().err
    assert main(args) == 2  # nothing listens on port 1
    assert "ecoshift hub" in capsys.readouterr().err
    assert main([*args, "--control-period", "0.015"]) == 2
    assert "control_period_s" in capsys.readouterr().err


def _random_frames(codec: Codec, n: int, seed: int = 7) -> list[can.Message]:
    """Frames a node must survive: the controller's IDs (and EEC1, our own) with random payloads,
    some with a valid counter and checksum, random DLCs, random IDs, 11-bit, remote, error."""
    from controller import j1939

    rng = np.random.default_rng(seed)
    names = ["TSC1", "XBR", "TC1", "EcoStatus", "EcoBhvTorque", "EcoBhvGear", "EEC1"]
    out = []
    for _ in range(n):
        r = rng.random()
        name = names[rng.integers(len(names))]
        can_id = codec[name].frame_id if r < 0.8 else int(rng.integers(0, 1 << 29))
        dlc = 8 if rng.random() < 0.85 else int(rng.integers(0, 9))
        data = bytearray(rng.integers(0, 256, dlc, dtype=np.uint8).tobytes())
        cm = codec[name]
        if r < 0.8 and dlc == 8 and cm.fold is not None and rng.random() < 0.5:
            spec = cm.integrity
            cnt = cm.layout.signals[cm.counter_index]
            counter = int(rng.integers(0, spec.counter_modulo))
            raw = int.from_bytes(data, "little") & ~(0xFF << 56)
            raw |= counter << cnt.shift
            data = bytearray(raw.to_bytes(8, "little"))
            data[7] |= cm.fold(j1939.checksum_sum(can_id, data, counter)) << (
                cm.checksum_shift - 56
            )
        out.append(
            can.Message(
                arbitration_id=can_id if rng.random() < 0.97 else can_id & 0x7FF,
                data=bytes(data),
                is_extended_id=can_id > 0x7FF,
                is_remote_frame=bool(rng.random() < 0.01),
                is_error_frame=bool(rng.random() < 0.01),
            )
        )
    return out


def test_random_frames_never_crash_the_node_and_every_frame_is_accounted(tmp_path):
    from controller.bus import BusConfig, CanPort
    from plant_sim.can_node import NodeConfig, PlantNode

    channel = f"fuzz-{os.getpid()}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    sender = can.Bus(interface="virtual", channel=channel)
    port = CanPort(node_bus, BusConfig("virtual", channel, None, {}))
    cycle = write_cycle(tmp_path / "c.csv", [(0, 0), (5, 3), (10, 3)])
    node = PlantNode(port, load_cycle(str(cycle)), NodeConfig(max_periods=40))
    frames = _random_frames(node.codec, 10_000)
    for msg in frames:  # queued before the run: the first period drains them all
        sender.send(msg)
    res = node.run()
    sender.shutdown()
    port.shutdown()
    assert res.error is None and res.stats.periods == 40
    bus = res.bus
    rej = bus["rejected"]
    accounted = (
        sum(bus["received"].values())
        + sum(sum(rej[k].values()) for k in ("unknown_ids", "bad_length", "bad_checksum"))
        + sum(rej["bad_counter"].values())
        + sum(rej["foreign_plant_address"].values())
        + rej["error_frames"]
        + rej["remote_frames"]
    )
    assert accounted == bus["frames_received"] == len(frames)
    assert bus["received"]["TSC1"] > 50 and sum(rej["bad_checksum"].values()) > 500
    assert rej["foreign_plant_address"]["EEC1"] > 500
    assert np.all(np.isfinite(res.trace["speed_mps"]))
