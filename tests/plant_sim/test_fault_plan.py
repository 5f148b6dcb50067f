"""The fault plan's per-frame decisions (pure) and the relay between two real hubs."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import can
import pytest

from plant_sim.fault_plan import (
    Fault,
    FaultInjector,
    FaultPlan,
    FaultPlanError,
    Frame,
    load_plan,
    parse_fault_spec,
)

NAMES = {"TSC1": 0x0C000027, "TC1": 0x0C010327, "CCVS1": 0x18FEF117}


def _run(plan: FaultPlan, frames, direction="a2b", dt=0.001):
    inj = FaultInjector(plan, direction)
    out = []
    for i, f in enumerate(frames):
        out += inj.on_frame(f, i * dt)
        out += inj.tick(i * dt)
    out += inj.flush(len(frames) * dt)
    inj.stats.sent = len(out)
    return inj, out


def _frames(n, can_id=0x18FEF117):
    return [Frame(can_id, bytes([i % 256] * 8)) for i in range(n)]


def test_drop_rate_is_seeded_and_counted():
    plan = FaultPlan(seed=3, faults=(Fault("drop", p=0.1),))
    inj, out = _run(plan, _frames(10_000))
    assert 900 < inj.stats.faults["drop"] < 1100
    assert len(out) == 10_000 - inj.stats.faults["drop"]
    assert inj.stats.balance() == 0 and len(inj.events) == inj.stats.faults["drop"]
    _, out2 = _run(plan, _frames(10_000))
    assert [r.frame for r in out2] == [r.frame for r in out]  # same seed, same faults
    inj3, _ = _run(FaultPlan(seed=4, faults=plan.faults), _frames(10_000))
    assert inj3.stats.faults["drop"] != inj.stats.faults["drop"]


def test_ids_and_direction_limit_a_fault():
    plan = FaultPlan(
        faults=(Fault("drop", ids=frozenset({0x0C000027 & 0x03FFFFFF}), direction="b2a"),)
    )
    tsc1 = [Frame(0x0C000027, b"\x00" * 8)] * 10
    other = [Frame(0x18FEF117, b"\x00" * 8)] * 10
    _, out = _run(plan, tsc1 + other, "b2a")
    assert [r.frame.can_id for r in out] == [0x18FEF117] * 10
    # another priority of the same PGN + SA is the same message
    _, out = _run(plan, [Frame(0x18000027, b"\x00" * 8)], "b2a")
    assert out == []
    _, out = _run(plan, tsc1, "a2b")  # the other direction is untouched
    assert len(out) == 10


def test_delay_fixed_and_jittered():
    plan = FaultPlan(faults=(Fault("delay", delay_ms=5, jitter_ms=10),))
    inj, out = _run(plan, _frames(500), dt=0.0)
    delays = [r.t_s for r in out]
    assert min(delays) >= 0.005 and max(delays) < 0.015 and max(delays) - min(delays) > 0.008
    assert inj.stats.faults["delay"] == 500


def test_duplicate_bitflip_truncate():
    inj, out = _run(FaultPlan(faults=(Fault("duplicate", p=1.0),)), _frames(10))
    assert len(out) == 20 and inj.stats.balance() == 0
    inj, out = _run(FaultPlan(faults=(Fault("bitflip", bits=3),)), _frames(100))
    for src, r in zip(_frames(100), out):
        diff = int.from_bytes(src.data, "big") ^ int.from_bytes(r.frame.data, "big")
        assert bin(diff).count("1") == 3
    inj, out = _run(FaultPlan(faults=(Fault("truncate"),)), _frames(100))
    assert all(len(r.frame.data) < 8 for r in out) and len(out) == 100


def test_reorder_releases_after_later_frames_or_the_hold_time():
    plan = FaultPlan(seed=1, faults=(Fault("reorder", p=0.3, window=3),))
    frames = _frames(1000)
    inj, out = _run(plan, frames)
    got = [r.frame.data[0] for r in out]
    assert sorted(got) == sorted(f.data[0] for f in frames)  # nothing lost
    assert got != [f.data[0] for f in frames]  # but not in order
    assert inj.stats.faults["reorder"] > 200 and inj.stats.pending == 0
    # traffic stops: the held frame still leaves after hold_ms
    inj = FaultInjector(FaultPlan(faults=(Fault("reorder", p=1.0, hold_ms=20),)), "a2b")
    assert inj.on_frame(_frames(1)[0], 0.0) == []
    assert inj.tick(0.019) == []
    assert len(inj.tick(0.021)) == 1


def test_outage_bursts_and_babble_floods():
    outage = Fault("outage", duration_ms=100, every_ms=1000, start_ms=500)
    assert outage.burst_at(0.4) is None and outage.burst_at(0.55) == (0, 0.5)
    assert outage.burst_at(1.59) == (1, 1.5) and outage.burst_at(1.61) is None
    assert outage.onsets(3.0) == [0.5, 1.5, 2.5]
    inj, out = _run(FaultPlan(faults=(outage,)), _frames(3000))  # 3 s at 1 kHz
    assert inj.stats.faults["outage"] == 300 and len(out) == 2700
    babble = Fault("babble", duration_ms=100, start_ms=0, rate_hz=5000, babble_id=0)
    inj = FaultInjector(FaultPlan(faults=(babble,)), "a2b")
    n = sum(len(inj.tick(t / 1000)) for t in range(200))
    assert 495 <= n <= 505 and inj.stats.faults["babble"] == n


def test_specs_and_plan_files_name_their_errors(tmp_path):
    f = parse_fault_spec("drop:p=0.05,ids=TSC1+TC1,dir=b2a", NAMES)
    assert f.p == 0.05 and f.direction == "b2a" and len(f.ids) == 2
    with pytest.raises(FaultPlanError, match="unknown fault kind 'explode'"):
        parse_fault_spec("explode:p=1")
    with pytest.raises(FaultPlanError, match="id 'TSC9'"):
        parse_fault_spec("drop:ids=TSC9", NAMES)
    with pytest.raises(FaultPlanError, match=r"p=2.0 outside"):
        parse_fault_spec("drop:p=2")
    with pytest.raises(FaultPlanError, match="needs duration_ms"):
        parse_fault_spec("outage:every_ms=100")
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"seed": 5, "faults": [{"kind": "drop", "p": 0.1, "bogus": 1}]}))
    with pytest.raises(FaultPlanError, match=r"plan.json: faults\[0\]: unknown field\(s\) bogus"):
        load_plan(path)
    path.write_text(json.dumps({"seed": 5, "faults": [{"kind": "delay", "delay_ms": 3}]}))
    plan = load_plan(path)
    assert plan.seed == 5 and plan.faults[0].delay_ms == 3.0


def test_relay_between_two_hubs_counts_every_frame(tmp_path):
    """The real CLI process between two real hubs: what B receives matches the relay's counts."""
    from hub_process import start_hub_process, stop_process

    (ha, url_a), (hb, url_b) = start_hub_process(), start_hub_process()
    log, out_json = tmp_path / "faults.csv", tmp_path / "fb.json"
    relay = subprocess.Popen(
        [sys.executable, "-m", "ecoshift.cli", "faultbus", "--a-interface", "remote",
         "--a-channel", url_a, "--b-interface", "remote", "--b-channel", url_b,
         "--fault", "drop:p=0.1,ids=TSC1", "--fault", "duplicate:p=0.05",
         "--fault", "bitflip:p=0.05,dir=a2b", "--seed", "9",
         "--fault-log", str(log), "--json", str(out_json)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert relay.stdout.readline().startswith("faultbus relaying")
        with (
            can.Bus(interface="remote", channel=url_a) as a,
            can.Bus(interface="remote", channel=url_b) as b,
        ):
            n = 2000
            for i in range(n):
                can_id = 0x0C000027 if i % 2 else 0x18FEF117
                a.send(can.Message(arbitration_id=can_id, data=i.to_bytes(8, "big")))
                if i % 50 == 0:
                    time.sleep(0.005)
            got = []
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                m = b.recv(0.5)
                if m is None:
                    break
                got.append(m)
        relay.terminate()
        out, err = relay.communicate(timeout=20)
    finally:
        stop_process(relay)
        stop_process(ha)
        stop_process(hb)
    assert relay.returncode == 0, out + err
    s = json.loads(out_json.read_text())
    a2b = s["directions"]["a2b"]
    assert a2b["received"] == n and a2b["sent"] == len(got) and a2b["balance"] == 0
    f = a2b["faults"]
    assert 60 < f["drop"] < 140 and f["duplicate"] > 50 and f["bitflip"] > 50
    assert len(got) == n - f["drop"] + f["duplicate"]
    lines = log.read_text().splitlines()
    assert lines[0] == "t_s,direction,kind,can_id,detail"
    assert len(lines) - 1 == sum(f.values()) == s["fault_log_lines"]
    assert sum(1 for x in lines if ",drop,0x0C000027," in x) == f["drop"]  # drops only on TSC1
