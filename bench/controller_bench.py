"""Controller hot path in process: decode → infer → encode, against a cantools + torch anchor.

    python bench/controller_bench.py [--policy policies/rl_a.onnx] [--cycles 5000]

One sample = one control cycle as the controller does it on a trigger: decode the period's
state frames (CCVS1, ACCS, EEC2, EBC1, ETC2, ETC1, EEC1), build s = [V_e, A_e, A_des, n_g],
run the actor, and encode the commands (TSC1 with counter and checksum, TC1, XBR). The anchor
does the same with cantools (``decode_message`` / ``encode_message``) and the torch actor run
eagerly (``torch.no_grad``). Both use the same frames, recorded from a baseline run of the
simulator. The supervisor is timed separately (it runs in both designs). Targets: ecoshift
p50 ≤ 30 µs, p99 ≤ 100 µs. Without ``--policy``, a freshly initialised 3×256 actor is exported
to a temporary file (same graph and cost as a trained one).
"""

from __future__ import annotations

import argparse
import gc
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from controller.codec import Codec
from controller.pedals import PedalMap
from controller.policy import OnnxPolicy

STATE = ("ETC2", "EBC1", "EEC2", "ACCS", "ETC1", "EEC1", "CCVS1")


def recorded_frames(n: int) -> list[list[tuple[int, bytes]]]:
    """Per-period state frames from a baseline run on hudds (the plant's own encoder)."""
    from controller.engine_map import load_engine_map
    from plant_sim.frames import SensorEncoder
    from plant_sim.vehicle import ActuatorCommand, SingleVehiclePlant

    codec = Codec.load()
    enc = SensorEncoder(codec, load_engine_map())
    plant = SingleVehiclePlant("hudds")
    out = plant.reset()
    periods = []
    while len(periods) < n:
        if plant.done:
            out = plant.reset()
        frames = []
        for name in STATE:
            data = (
                enc.eec1(out, out.nominal_friction_torque_nm)
                if name == "EEC1"
                else enc.encode(name, out)
            )
            frames.append((codec[name].frame_id, data))
        periods.append(frames)
        out = plant.step(ActuatorCommand())
    return periods


def _percentiles(ns) -> tuple[float, float]:
    ns = np.sort(np.asarray(ns)) / 1000.0
    return float(ns[len(ns) // 2]), float(ns[int(len(ns) * 0.99)])


def bench_ecoshift(periods, policy: OnnxPolicy) -> list[int]:
    codec = Codec.load()
    pedals = PedalMap()
    mask = np.ones((1, 3), np.float32)
    obs = np.zeros((1, 4), np.float32)
    _tsc1, tc1, _xbr = codec["TSC1"], codec["TC1"], codec["XBR"]
    tsc1_vals = [2, 0, 3, None, 0.0, 7, 31, 0.0, 0, 0]
    tc1_vals = [None] * len(tc1.layout.signals)
    tc1_idx = tc1.index["TransRequestedGear"]
    xbr_vals = [0.0, 0, 3, 0, 0.0, 0, 0]
    decode = codec.decode
    accel_fs, brake_fs = pedals.accel_full_scale_mps2, pedals.brake_full_scale_mps2
    clock = time.perf_counter_ns
    out = []
    counter = 0
    for frames in periods:
        t0 = clock()
        d = {}
        for can_id, data in frames:
            m = decode(can_id, data)
            d[m.message.layout.name] = m
        acc = d["EEC2"].values[4] or 0.0
        brk = d["EBC1"].values[4] or 0.0
        obs[0, 0] = (d["CCVS1"].values[4] or 0.0) / 3.6
        obs[0, 1] = d["ACCS"].values[1] or 0.0
        obs[0, 2] = -brk / 100.0 * brake_fs if brk > 0.0 else acc / 100.0 * accel_fs
        obs[0, 3] = d["ETC2"].values[0] or 1.0
        mean, _std, logits = policy._run(obs, mask)
        pct = min(max(float(mean[0]) * 40.0 + 20.0, 0.0), 100.0)
        whole = math.floor(pct)
        tsc1_vals[4] = whole
        tsc1_vals[7] = round((pct - whole) / 0.125) * 0.125 if pct - whole < 0.875 else 0.875
        codec.encode("TSC1", tsc1_vals, counter=counter)
        counter = (counter + 1) % 8
        tc1_vals[tc1_idx] = ("Downshift1", "HoldCurrentGear", "Upshift1")[int(logits[0].argmax())]
        tc1.encode_values(tc1_vals)
        codec.encode("XBR", xbr_vals, counter=counter)
        out.append(clock() - t0)
    return out


def bench_anchor(periods, torch_actor) -> list[int]:
    import cantools
    import torch

    from controller.layout import default_dbc_path

    db = cantools.database.load_file(str(default_dbc_path()))
    pedals = PedalMap()
    mask = torch.ones((1, 3))
    clock = time.perf_counter_ns
    out = []
    for frames in periods:
        t0 = clock()
        d = {}
        for can_id, data in frames:
            msg = db.get_message_by_frame_id(can_id)
            d[msg.name] = db.decode_message(can_id, data, decode_choices=False)
        obs = torch.tensor(
            [
                [
                    d["CCVS1"]["WheelBasedVehicleSpeed"] / 3.6,
                    d["ACCS"]["LongitudinalAcceleration"],
                    float(pedals.to_accel(d["EEC2"]["AccelPedalPos1"], d["EBC1"]["BrakePedalPos"])),
                    d["ETC2"]["TransSelectedGear"],
                ]
            ],
            dtype=torch.float32,
        )
        with torch.no_grad():
            mean, _std, _logits = torch_actor(obs, mask)
        pct = float(np.clip(float(mean[0]) * 40.0 + 20.0, 0.0, 100.0))
        db.encode_message(
            "TSC1",
            {
                "EngOverrideCtrlMode": 2,
                "EngRqedSpeedCtrlConditions": 0,
                "OverrideCtrlModePriority": 3,
                "EngRqedSpeed_SpeedLimit": 0,
                "EngRqedTorque_TorqueLimit": math.floor(pct),
                "TSC1TransmissionRate": 7,
                "TSC1ControlPurpose": 31,
                "EngRqedTorqueHighResolution": 0,
                "TSC1MessageCounter": 0,
                "TSC1MessageChecksum": 0,
            },
        )
        db.encode_message("TC1", {s.name: s.minimum for s in db.get_message_by_name("TC1").signals})
        out.append(clock() - t0)
    return out


def _actor_and_file(tmp: Path, policy: str | None):
    import torch

    from training.export import PolicyMetadata, Provenance, export_policy
    from training.networks import Actor

    torch.manual_seed(0)
    actor = Actor(np.array([10.0, 0.0, 0.0, 5.0]), np.array([8.0, 0.5, 0.5, 3.0]))
    actor.eval()
    if policy:
        return actor, OnnxPolicy(policy)
    meta = PolicyMetadata(
        torque_scale_nm=20000.0,
        control_period_s=0.1,
        dbc_sha256="0" * 64,
        gear_ratios=(11.706, 8.2, 6.06, 4.49, 3.32, 2.46, 1.82, 1.35, 1.0, 0.74),
        final_drive=4.33,
        reward_weights=(0.65, 0.095, 0.15, 0.1, 0.005),
        reward_set="A",
        provenance=Provenance("bench/controller_bench.py", 0, "bench", 0.0, "none", 0),
    )
    path = tmp / "bench_actor.onnx"
    export_policy(actor, path, meta, parity_states=1000)
    return actor, OnnxPolicy(path)


# ----------------------------------------------------------------- authentication (SecOC)
def bench_authentication(periods, rounds: int = 3) -> dict[str, tuple[float, float]]:
    """What ``--key`` adds to a control cycle: the cycle's frames (TSC1, XBR, TC1, EcoStatus)
    encoded and sent on a python-can virtual bus through the controller's own
    ``Controller._send``, without and with the Authenticator (AES-CMAC over the group + one
    EcoAuth frame more on the bus). Interleaved per cycle so load hits both alike."""
    import can

    from controller import supervisor as sv
    from controller.bus import BusConfig, CanPort
    from controller.pipeline import BaselinePolicy, ControlPipeline
    from controller.run import CommandEncoder, Controller
    from controller.secoc import Authenticator

    codec = Codec.load()
    channel = f"auth-bench-{time.time()}"
    bus = can.Bus(interface="virtual", channel=channel)
    sink = can.Bus(interface="virtual", channel=channel)
    port = CanPort(bus, BusConfig("virtual", channel, None, {}))
    ctl = Controller(port, ControlPipeline(BaselinePolicy()), codec, policy_id=0)
    ids = {n: codec[n].frame_id for n in ("TSC1", "XBR", "TC1", "EcoAuth")}
    auth = Authenticator(bytes(range(16)), ids)
    enc = CommandEncoder(codec, 0)
    cmd = sv.handback_command(sv.Mode.ACTIVE)
    clock = time.perf_counter_ns
    plain, keyed, secure_only = [], [], []
    for _ in range(rounds):
        for _frames in periods:
            frames = [enc.tsc1(cmd), enc.xbr(cmd), enc.tc1(cmd), enc.status(cmd, True)]
            ctl.auth = None
            t0 = clock()
            ctl._send(frames)
            plain.append(clock() - t0)
            ctl.auth = auth
            t0 = clock()
            ctl._send(frames)
            keyed.append(clock() - t0)
            t0 = clock()
            auth.secure(frames)
            secure_only.append(clock() - t0)
            while sink.recv(0) is not None:
                pass
    bus.shutdown()
    sink.shutdown()
    return {
        "send, no key": _percentiles(plain),
        "send, with key": _percentiles(keyed),
        "Authenticator.secure alone": _percentiles(secure_only),
    }


def report_authentication(periods, hot_path_p50_us: float | None = None) -> None:
    res = bench_authentication(periods)
    (p50, p99), (k50, k99) = res["send, no key"], res["send, with key"]
    print()
    print("authentication (--key): a cycle's commands sent through Controller._send")
    print(f"{'path':<34} {'p50 us':>8} {'p99 us':>8}")
    for name, (a, b) in res.items():
        print(f"{name:<34} {a:8.1f} {b:8.1f}")
    extra = k50 - p50
    anchor = f" ({extra / hot_path_p50_us:.2f}x the hot path p50)" if hot_path_p50_us else ""
    print(f"added per cycle: p50 {extra:.1f} us, p99 {k99 - p99:.1f} us{anchor}")
    print(f"target p50 <= 20 us: {'met' if extra <= 20 else 'MISSED'}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", help="policy file (default: export a fresh 3x256 actor)")
    p.add_argument("--cycles", type=int, default=5000)
    p.add_argument(
        "--auth-only", action="store_true", help="only the authentication section (no torch)"
    )
    args = p.parse_args()
    if args.auth_only:
        report_authentication(recorded_frames(args.cycles))
        return
    import torch

    torch.set_num_threads(1)
    periods = recorded_frames(args.cycles)
    with tempfile.TemporaryDirectory() as tmp:
        actor, policy = _actor_and_file(Path(tmp), args.policy)
        gc.disable()
        bench_ecoshift(periods[:300], policy)
        ours = bench_ecoshift(periods, policy)
        bench_anchor(periods[:100], actor)
        theirs = bench_anchor(periods, actor)
        t_infer = []
        obs, mask = np.zeros((1, 4), np.float32), np.ones((1, 3), np.float32)
        for _ in range(len(periods)):
            t0 = time.perf_counter_ns()
            policy._run(obs, mask)
            t_infer.append(time.perf_counter_ns() - t0)
        gc.enable()
    o50, o99 = _percentiles(ours)
    a50, a99 = _percentiles(theirs)
    i50, i99 = _percentiles(t_infer)
    print(f"cycles: {len(periods)} (hudds baseline frames, {len(STATE)} state frames per cycle)")
    print(f"{'path':<34} {'p50 us':>8} {'p99 us':>8}")
    print(f"{'ecoshift (codec + onnxruntime)':<34} {o50:8.1f} {o99:8.1f}")
    print(f"{'  of which onnxruntime run':<34} {i50:8.1f} {i99:8.1f}")
    print(f"{'anchor (cantools + torch eager)':<34} {a50:8.1f} {a99:8.1f}")
    print(f"ratio anchor/ecoshift: p50 {a50 / o50:.1f}x, p99 {a99 / o99:.1f}x")
    print(
        f"targets p50 <= 30 us: {'met' if o50 <= 30 else 'MISSED'}; "
        f"p99 <= 100 us: {'met' if o99 <= 100 else 'MISSED'}"
    )
    report_authentication(periods, o50)


if __name__ == "__main__":
    main()
