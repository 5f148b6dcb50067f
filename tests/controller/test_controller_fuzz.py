"""Fuzz the controller process's receive → decide → send path with 10^5 random frames.

A real python-can virtual bus carries a simulated truck's frames (a baseline drive from the
plant's own encoder) interleaved with random traffic: random IDs, IDs of our own PGNs with
random payloads, every DLC, CAN FD lengths. The controller's own code ingests, decides and sends;
every command it sends must be inside the supervisor's envelope, and nothing may raise.
"""

from __future__ import annotations

import random

import can
import numpy as np

from controller import supervisor as sv
from controller.bus import BusConfig, CanPort
from controller.codec import Codec
from controller.engine_map import load_engine_map
from controller.pipeline import BaselinePolicy, ControlPipeline, paper_limits
from controller.run import TRIGGER, Controller
from plant_sim.frames import BURST_ORDER, SensorEncoder
from plant_sim.vehicle import ActuatorCommand, SingleVehiclePlant

N_RANDOM = 100_000


def _random_frame(rng: random.Random, plant_ids: list[int]) -> can.Message:
    kind = rng.random()
    if kind < 0.003:  # garbage payloads on the IDs the controller listens to
        can_id = rng.choice(plant_ids)
        if rng.random() < 0.3:
            can_id = (can_id & 0x03FFFFFF) | (rng.randrange(8) << 26)  # another priority
        return can.Message(arbitration_id=can_id, is_extended_id=True, data=rng.randbytes(8))
    if kind < 0.02:  # wrong lengths on our IDs (including CAN FD lengths)
        dlc = rng.choice((0, 1, 3, 7, 12, 64))
        return can.Message(
            arbitration_id=rng.choice(plant_ids),
            is_extended_id=True,
            data=rng.randbytes(dlc),
            is_fd=dlc > 8,
        )
    if kind < 0.9:
        can_id = rng.randrange(1 << 29)
        if (can_id & 0xFF) == 0x27:
            can_id ^= 0x01  # keep our own address out: that is a (tested) fault latch
        dlc = rng.choice((0, 3, 8, 8, 8))
        return can.Message(arbitration_id=can_id, is_extended_id=True, data=rng.randbytes(dlc))
    can_id = rng.randrange(1 << 11)
    return can.Message(
        arbitration_id=can_id, is_extended_id=False, data=rng.randbytes(rng.randrange(9))
    )


def test_random_frames_never_raise_and_never_leave_the_envelope():
    rng = random.Random(7)
    codec = Codec.load()
    channel = f"fuzz-{rng.random()}"
    ctl_bus = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    spy = can.Bus(interface="virtual", channel=channel)
    port = CanPort(ctl_bus, BusConfig("virtual", channel, None, {}))
    pipeline = ControlPipeline(BaselinePolicy(), limits=paper_limits())
    ctl = Controller(port, pipeline, codec, policy_id=0)
    enc = SensorEncoder(codec, load_engine_map())
    plant = SingleVehiclePlant("nycc")
    out = plant.reset()
    plant_ids = [codec[m].frame_id for m in BURST_ORDER if m != "EC1"]
    sent_random = 0
    violations = []
    try:
        period = 0
        while sent_random < N_RANDOM:
            if plant.done:
                out = plant.reset()
            frames = []
            for name in BURST_ORDER:
                if name == "EEC1":
                    frames.append(
                        (name, codec[name].frame_id, enc.eec1(out, out.nominal_friction_torque_nm))
                    )
                elif name == "EEC3":
                    frames.append(
                        (
                            name,
                            codec[name].frame_id,
                            enc.eec3(enc.friction_pct_on_bus(out.nominal_friction_torque_nm)),
                        )
                    )
                elif name == "EcoSwitches":
                    # the driver toggles eco-assist every 5 s (re-entry needs an edge)
                    on = (out.time_s % 5.0) >= 0.3
                    frames.append((name, codec[name].frame_id, enc.eco_switches(on)))
                elif name == "EC1":
                    if period % 50 == 0:
                        frames += [("EC1", i, d) for i, d in enc.ec1_frames()]
                else:
                    frames.append((name, codec[name].frame_id, enc.encode(name, out)))
            for _ in range(40):  # random traffic before, between and after the real frames
                frames.insert(rng.randrange(len(frames)), ("random", None, None))
            for name, can_id, data in frames:
                if name == "random":
                    plant_bus.send(_random_frame(rng, plant_ids))
                    sent_random += 1
                else:
                    plant_bus.send(
                        can.Message(arbitration_id=can_id, data=data, is_extended_id=True)
                    )
            while (msg := port.recv(0.0)) is not None:
                if ctl.inputs.ingest(msg, ctl.now_s + ctl.period_s) == TRIGGER:
                    ctl.run_cycle(0.0)
                    r = ctl.inputs.readings(ctl.now_s)
                    inputs = pipeline.supervisor_inputs(r)
                    if not sv.command_in_envelope(ctl.command, inputs, pipeline.limits):
                        violations.append(
                            sv.envelope_violations(ctl.command, inputs, pipeline.limits)
                        )
            cmd = ctl.command
            engine = None
            if (
                cmd.override_mode is sv.OverrideMode.TORQUE_CONTROL
                and cmd.engine_torque_pct is not None
            ):
                engine = cmd.engine_torque_pct * 12.0 - out.nominal_friction_torque_nm
            out = plant.step(ActuatorCommand(engine_torque_request_nm=engine))
            period += 1
        # every frame the controller sent is a valid frame of ours
        n_sent = 0
        while (m := spy.recv(0.0)) is not None:
            if not m.is_extended_id or (m.arbitration_id & 0xFF) != 0x27:
                continue
            n_sent += 1
            assert codec.decode(m.arbitration_id, bytes(m.data)) is not None, m
    finally:
        for b in (ctl_bus, plant_bus, spy):
            b.shutdown()
    assert sent_random >= N_RANDOM
    assert not violations, violations[:3]
    assert ctl.cycles >= period * 0.99  # the real triggers got through the garbage
    assert n_sent >= 4 * ctl.cycles
    assert (
        sum(codec.stats.bad_length.values()) > 1000 and sum(codec.stats.unknown_ids.values()) > 1000
    )
    assert np.isfinite(ctl.summary()["latency_us"]["p50"])
    assert ctl.modes.get("ACTIVE", 0) > 0.2 * ctl.cycles  # the envelope was really exercised
