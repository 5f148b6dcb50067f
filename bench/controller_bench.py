"""Controller hot path in process: decode → infer → encode, against a cantools + torch anchor.

    python bench/controller_bench.py [--policy policies/rl_a.onnx] [--cycles 5000]

One sample = one control cycle as the controller does it on a trigger: decode the period's
state frames (CCVS1, ACCS, EEC2, EBC1, ETC2, ETC1, EEC1), build s = [V_e, A_e, A_des, n_g],
run the actor, and encode the commands (TSC1 with counter and checksum, TC1, XBR). The anchor
does the same with cantools (``decode_message`` / ``encode_message``) and the torch actor run
eagerly (``torch.no_grad``). Both use the same frames, recorded from a baseline run of the
simulator.

The figure judged against the targets (p50 ≤ 30 µs, p99 ≤ 100 µs) is the controller's whole
cycle (``controller_cycle_bench``): the frames of a closed-loop period ingested by
``BusInputs``, the readings, ``ControlPipeline.cycle`` (observation, actor, actuation split,
supervisor) and the four command frames, with the supervisor ACTIVE as in a drive; wall and
CPU time are both printed, with the load average. Without ``--policy``, a freshly initialised
3×256 actor is exported to a temporary file (same graph and cost as a trained one).
"""

from __future__ import annotations

import argparse
import functools
import gc
import math
import os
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


def bench_ecoshift(periods, infer) -> list[int]:
    """decode -> obs -> ``infer(v, a, a_des, gear) -> (torque_norm, gear_idx)`` -> encode."""
    codec = Codec.load()
    pedals = PedalMap()
    _tsc1, tc1, _xbr = codec["TSC1"], codec["TC1"], codec["XBR"]
    tsc1_vals = [2, 0, 3, None, 0.0, 7, 31, 0.0, 0, 0]
    tc1_vals = [None] * len(tc1.layout.signals)
    tc1_idx = tc1.index["TransRequestedGear"]
    xbr_vals = [0.0, 0, 3, 0, 0.0, 0, 0]
    gears = ("Downshift1", "HoldCurrentGear", "Upshift1")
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
        mean, gear_idx = infer(
            (d["CCVS1"].values[4] or 0.0) / 3.6,
            d["ACCS"].values[1] or 0.0,
            -brk / 100.0 * brake_fs if brk > 0.0 else acc / 100.0 * accel_fs,
            d["ETC2"].values[0] or 1.0,
        )
        pct = min(max(mean * 40.0 + 20.0, 0.0), 100.0)
        whole = math.floor(pct)
        tsc1_vals[4] = whole
        tsc1_vals[7] = round((pct - whole) / 0.125) * 0.125 if pct - whole < 0.875 else 0.875
        codec.encode("TSC1", tsc1_vals, counter=counter)
        counter = (counter + 1) % 8
        tc1_vals[tc1_idx] = gears[gear_idx]
        tc1.encode_values(tc1_vals)
        codec.encode("XBR", xbr_vals, counter=counter)
        out.append(clock() - t0)
    return out


def ort_infer(policy: OnnxPolicy):
    """onnxruntime through the policy's pre-bound IOBinding (what OnnxPolicy runs per cycle)."""
    obs, mask = policy._obs1, policy._mask1
    mask[...] = 1.0
    io, sess, out = policy._io1, policy._sess, policy._out1
    mean_out, logits_out = out["torque_mean"], out["gear_logits"]

    def infer(v, a, ades, gear):
        obs[0, 0], obs[0, 1], obs[0, 2], obs[0, 3] = v, a, ades, gear
        sess.run_with_iobinding(io)
        return float(mean_out[0, 0]), int(logits_out[0].argmax())

    return infer


def c_infer(policy):
    """The generated C through ctypes (what CPolicy runs per cycle)."""
    c = policy.c
    obs, mask, step, torque, gear = c.obs, c.mask, c.step, c.torque, c.gear
    mask[0] = mask[1] = mask[2] = 1
    dist = c.dist
    del torque

    def infer(v, a, ades, g):
        obs[0], obs[1], obs[2], obs[3] = v, a, ades, g
        step()
        return dist.torque_mean, gear.value + 1

    return infer


def no_infer(v, a, ades, gear):
    return 0.0, 1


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


def _interleaved(paths: dict, chunks: list, rounds: int = 5) -> dict[str, list[int]]:
    """Run every path in turn on the same chunk of periods, ``rounds`` times, so a shared
    machine's load swings hit all paths alike (the ratios stay meaningful while others run)."""
    out: dict[str, list[int]] = {name: [] for name in paths}
    for r in range(rounds):
        chunk = chunks[r % len(chunks)]
        for name, fn in paths.items():
            out[name] += fn(chunk)
    return out


def bench_call(fn, n: int) -> list[int]:
    clock = time.perf_counter_ns
    out = []
    for _ in range(n):
        t0 = clock()
        fn()
        out.append(clock() - t0)
    return out


def recorded_bursts(n: int) -> list[list[tuple[int, bytes]]]:
    """Per-period frames as the controller receives them in a closed-loop drive on hudds: the
    plant node's whole burst (``plant_sim.frames.BURST_ORDER``: 10 frames, EEC3 every 250 ms,
    EC1 over BAM every 5 s), eco enabled at 1.5 s, the baseline policy driving through the
    controller chain (``plant_sim.pipeline_eval.CodecLink``), so the supervisor is ACTIVE on
    most cycles as in a real drive (the 7 state frames alone leave it PASSIVE)."""
    from controller.pipeline import BaselinePolicy, ControlPipeline
    from plant_sim.pipeline_eval import CodecLink
    from plant_sim.vehicle import SingleVehiclePlant

    link = CodecLink()
    burst: list[tuple[int, bytes]] = []
    feed = link._ingest

    def capture(can_id: int, data: bytes, stamp_s: float) -> None:
        burst.append((can_id, bytes(data)))
        feed(can_id, data, stamp_s)

    link._ingest = capture
    pipe = ControlPipeline(BaselinePolicy())
    plant = SingleVehiclePlant("hudds")
    out = plant.reset()
    periods: list[list[tuple[int, bytes]]] = []
    while len(periods) < n:
        if plant.done:
            out = plant.reset()
        burst = []
        res = pipe.cycle(link.readings(out, (len(periods) + 1) * 0.1))
        periods.append(burst)
        out = plant.step(link.command(res.command, out))
    return periods


def _controller_parts(policy):
    """The controller process's own parts (minus the socket), as ``Controller`` builds them."""
    import can

    from controller.pipeline import ControlPipeline
    from controller.run import BusInputs, CommandEncoder

    codec = Codec.load()
    return BusInputs(codec), CommandEncoder(codec, policy.policy_id), ControlPipeline(policy), can


def controller_cycle_bench(periods, policy, modes: dict | None = None) -> tuple[list, int]:
    """The controller process's own cycle on a trigger, minus the socket: BusInputs.ingest of
    the period's frames, readings, ControlPipeline.cycle (observation, policy, actuation split,
    supervisor) and the CommandEncoder frames (TSC1, XBR, TC1, EcoStatus), on the control clock
    as ``controller.run`` keeps it, from start-up (a fresh controller: the eco-enable edge at
    1.5 s makes the supervisor ACTIVE from cycle 16). Returns (wall ns per cycle, this thread's
    CPU ns for all cycles): on a shared machine the CPU time leaves out the time the OS gave to
    other processes. It is read once per call, not per cycle: reading the thread clock is a
    system call, and one per cycle slowed the cycles it surrounded on a loaded machine."""
    inputs, enc, pipe, can = _controller_parts(policy)
    msgs = [
        [can.Message(arbitration_id=i, data=d, is_extended_id=True) for i, d in frames]
        for frames in periods
    ]
    clock = time.perf_counter_ns
    wall = []
    c0 = time.thread_time_ns()
    for k, frames in enumerate(msgs):
        now = 0.1 * (k + 1)
        t0 = clock()
        for m in frames:
            inputs.ingest(m, now)
        res = pipe.cycle(inputs.readings(now))
        cmd = res.command
        enc.tsc1(cmd), enc.xbr(cmd), enc.tc1(cmd), enc.status(cmd, True)
        wall.append(clock() - t0)
        if modes is not None:
            modes[cmd.mode.name] = modes.get(cmd.mode.name, 0) + 1
    return wall, time.thread_time_ns() - c0


STAGES = ("ingest (frames -> BusInputs)", "readings", "observe + actor + split", "supervisor step")
STAGES += ("encode (TSC1, XBR, TC1, EcoStatus)",)


def controller_stage_bench(periods, policy) -> dict[str, list[int]]:
    """The same cycle cut into stages (``ControlPipeline.cycle`` unrolled: observe, propose,
    supervisor inputs + ``sv.step``), wall ns per stage: where the cycle's time goes."""
    from controller import supervisor as sv

    inputs, enc, pipe, can = _controller_parts(policy)
    msgs = [
        [can.Message(arbitration_id=i, data=d, is_extended_id=True) for i, d in frames]
        for frames in periods
    ]
    clock = time.perf_counter_ns
    out: dict[str, list[int]] = {name: [] for name in STAGES}
    lists = [out[name] for name in STAGES]
    for k, frames in enumerate(msgs):
        now = 0.1 * (k + 1)
        t0 = clock()
        for m in frames:
            inputs.ingest(m, now)
        t1 = clock()
        r = inputs.readings(now)
        t2 = clock()
        obs, mask, drive = pipe.observe(r)
        pipe.cycles += 1
        proposal = pipe.propose(r, obs, mask, drive)[1] if r.reference_torque_nm else None
        t3 = clock()
        pipe.state, cmd, _ = sv.step(pipe.state, pipe.supervisor_inputs(r), proposal, pipe.limits)
        t4 = clock()
        enc.tsc1(cmd), enc.xbr(cmd), enc.tc1(cmd), enc.status(cmd, True)
        t5 = clock()
        for dst, a, b in zip(lists, (t0, t1, t2, t3, t4), (t1, t2, t3, t4, t5)):
            dst.append(b - a)
    return out


def ort_option_sweep(model_bytes: bytes, n: int) -> list[tuple[str, float, float]]:
    """onnxruntime ``run`` alone under the session options that could matter at batch 1."""
    import onnxruntime as ort

    obs, mask = np.zeros((1, 4), np.float32), np.ones((1, 3), np.float32)
    feeds = {"obs": obs, "gear_mask": mask}

    def session(**kw):
        o = ort.SessionOptions()
        o.intra_op_num_threads = kw.get("threads", 1)
        o.inter_op_num_threads = 1
        o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        o.graph_optimization_level = kw.get("opt", ort.GraphOptimizationLevel.ORT_ENABLE_ALL)
        o.enable_mem_pattern = kw.get("mem_pattern", False)
        if "spin" in kw:
            o.add_session_config_entry("session.intra_op.allow_spinning", kw["spin"])
        o.log_severity_level = 3
        return ort.InferenceSession(model_bytes, o, providers=["CPUExecutionProvider"])

    rows = []
    base = OnnxPolicy.__new__(OnnxPolicy)
    for label, kw, bind in (
        ("shipped: 1 thread, ENABLE_ALL, IOBinding", {}, True),
        ("same, InferenceSession.run (no IOBinding)", {}, False),
        ("graph optimisation off", {"opt": ort.GraphOptimizationLevel.ORT_DISABLE_ALL}, True),
        ("mem pattern on", {"mem_pattern": True}, True),
        ("2 intra-op threads, spinning", {"threads": 2, "spin": "1"}, True),
        ("2 intra-op threads, no spinning", {"threads": 2, "spin": "0"}, True),
    ):
        sess = session(**kw)
        if bind:
            base._sess = sess
            base._bind_single()
            fn = functools.partial(sess.run_with_iobinding, base._io1)
        else:
            fn = functools.partial(sess.run, None, feeds)
        bench_call(fn, 200)
        p50, p99 = _percentiles(bench_call(fn, n))
        rows.append((label, p50, p99))
    return rows


def ort_profile(model_bytes: bytes, n: int = 2000) -> list[tuple[str, float]]:
    """Mean µs per call by operator type, from onnxruntime's own profiler."""
    import json
    import os

    import onnxruntime as ort

    o = ort.SessionOptions()
    o.intra_op_num_threads = o.inter_op_num_threads = 1
    o.enable_profiling = True
    o.log_severity_level = 3
    with tempfile.TemporaryDirectory() as tmp:
        o.profile_file_prefix = os.path.join(tmp, "ort")
        sess = ort.InferenceSession(model_bytes, o, providers=["CPUExecutionProvider"])
        feeds = {"obs": np.zeros((1, 4), np.float32), "gear_mask": np.ones((1, 3), np.float32)}
        for _ in range(n):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    by_op: dict[str, float] = {}
    total_run = 0.0
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            by_op[op] = by_op.get(op, 0.0) + e["dur"]
        elif e.get("cat") == "Session" and e["name"] == "model_run":
            total_run += e["dur"]
    rows = sorted(((op, us / n) for op, us in by_op.items()), key=lambda r: -r[1])
    kernels = sum(us for _, us in rows)
    return [("model_run (whole call)", total_run / n), ("sum of kernels", kernels), *rows]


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
        "--no-ort-sweep", action="store_true", help="skip the onnxruntime option sweep/profile"
    )
    p.add_argument(
        "--auth-only", action="store_true", help="only the authentication section (no torch)"
    )
    args = p.parse_args()
    if args.auth_only:
        report_authentication(recorded_frames(args.cycles))
        return
    import torch

    from controller.c_runtime import CPolicy, runtime_cflags

    torch.set_num_threads(1)
    load_start = os.getloadavg()
    periods = recorded_frames(args.cycles)
    bursts = recorded_bursts(args.cycles)
    per_round = max(len(periods) // 5, 1)
    with tempfile.TemporaryDirectory() as tmp:
        actor, policy = _actor_and_file(Path(tmp), args.policy)
        cpol = CPolicy(policy.path)
        ort_fn, c_fn = ort_infer(policy), c_infer(cpol)
        gc.disable()
        bench_ecoshift(periods[:300], ort_fn)
        bench_ecoshift(periods[:300], c_fn)
        bench_anchor(periods[:100], actor)
        chunks = [periods[i : i + per_round] for i in range(0, len(periods), per_round)]
        start_up = bursts[:per_round]  # every round: a fresh controller from start-up
        cpu: dict[str, list[int]] = {"ctl_c": [0, 0], "ctl_ort": [0, 0]}
        modes: dict[str, int] = {}
        stages: dict[str, list[int]] = {name: [] for name in STAGES}

        def ctl(key, pol):
            wall, c = controller_cycle_bench(start_up, pol, modes)
            cpu[key][0] += c
            cpu[key][1] += len(wall)
            return wall

        def staged():
            for name, v in controller_stage_bench(start_up, cpol).items():
                stages[name] += v
            return []

        controller_cycle_bench(bursts[:300], cpol)
        controller_cycle_bench(bursts[:300], policy)
        res = _interleaved(
            {
                "ort": lambda ch: bench_ecoshift(ch, ort_fn),
                "c": lambda ch: bench_ecoshift(ch, c_fn),
                "codec": lambda ch: bench_ecoshift(ch, no_infer),
                "anchor": lambda ch: bench_anchor(ch, actor),
                "ort_run": lambda ch: bench_call(
                    lambda: policy._sess.run_with_iobinding(policy._io1), len(ch)
                ),
                "c_step": lambda ch: bench_call(cpol.c.step, len(ch)),
                "ctl_c": lambda ch: ctl("ctl_c", cpol),
                "ctl_ort": lambda ch: ctl("ctl_ort", policy),
                "stages": lambda ch: staged(),
            },
            chunks,
        )
        sweep = [] if args.no_ort_sweep else ort_option_sweep(policy.path.read_bytes(), 3000)
        prof = [] if args.no_ort_sweep else ort_profile(policy.path.read_bytes())
        gc.enable()
    load_end = os.getloadavg()
    pc = {k: _percentiles(v) for k, v in res.items() if v}
    o50, o99 = pc["ort"]
    c50, c99 = pc["c"]
    a50, a99 = pc["anchor"]
    print(f"load average at start {load_start[0]:.2f}, at end {load_end[0]:.2f} (1 min; 2 cores)")
    print(
        f"cycles: {len(periods)} (hudds baseline frames, {len(STATE)} state frames per cycle), "
        "paths interleaved in 5 rounds"
    )
    print(f"C library: {cpol.library} (cc {' '.join(runtime_cflags())})")
    print(f"{'path: decode -> actor -> encode':<52} {'p50 us':>8} {'p99 us':>8}")
    rows = (
        ("ecoshift codec + C actor (ctypes)", "c"),
        ("  of which C step (ctypes call)", "c_step"),
        ("ecoshift codec + onnxruntime", "ort"),
        ("  of which onnxruntime run (IOBinding)", "ort_run"),
        ("  codec alone (7 decodes + 3 encodes)", "codec"),
        ("anchor (cantools + torch eager)", "anchor"),
    )
    for label, key in rows:
        print(f"{label:<52} {pc[key][0]:8.1f} {pc[key][1]:8.1f}")
    print(
        f"ratio anchor/C: p50 {a50 / c50:.1f}x, p99 {a99 / c99:.1f}x; "
        f"anchor/onnxruntime: p50 {a50 / o50:.1f}x, p99 {a99 / o99:.1f}x; "
        f"onnxruntime/C: p50 {o50 / c50:.1f}x"
    )
    n_frames = sum(len(b) for b in start_up) / len(start_up)
    total = sum(modes.values())
    mix = ", ".join(f"{m} {100.0 * k / total:.0f} %" for m, k in sorted(modes.items()))
    print(
        f"\nTHE HOT PATH (judged against the targets): the controller's whole cycle, "
        f"{n_frames:.1f} frames per period ingested (closed-loop hudds bursts, each round "
        f"{len(start_up)} periods from start-up), readings, observation, actor, actuation split, "
        f"supervisor, 4 frames encoded; modes: {mix}"
    )
    print(f"{'controller cycle':<36} {'wall p50':>9} {'wall p99':>9} {'CPU mean':>9}")
    for label, key in (("C actor (ctypes)", "ctl_c"), ("onnxruntime", "ctl_ort")):
        q50, q99 = pc[key]
        print(f"{label:<36} {q50:9.1f} {q99:9.1f} {cpu[key][0] / cpu[key][1] / 1000:9.1f}")
    for label, key in (("C", "ctl_c"), ("onnxruntime", "ctl_ort")):
        q50, q99 = pc[key]
        verdict = "PASS" if q50 <= 30 and q99 <= 100 else "MISSED"
        print(
            f"target with {label} (p50 <= 30 us, p99 <= 100 us, wall): {verdict} "
            f"(p50 {q50:.1f}, p99 {q99:.1f}; CPU time per cycle, mean "
            f"{cpu[key][0] / cpu[key][1] / 1000:.1f})"
        )
    print(f"anchor / controller cycle C, p50: {a50 / pc['ctl_c'][0]:.1f}x")
    print("controller cycle with C by stage (wall):")
    for name in STAGES:
        q50, q99 = _percentiles(stages[name])
        print(f"  {name:<50} {q50:8.1f} {q99:8.1f}")
    if sweep:
        print("\nonnxruntime run alone, by session options (batch 1):")
        for label, q50, q99 in sweep:
            print(f"  {label:<44} {q50:8.1f} {q99:8.1f}")
    if prof:
        print("onnxruntime profile, mean us per call:")
        for op, us in prof:
            print(f"  {op:<44} {us:8.1f}")
    report_authentication(periods, pc["ctl_c"][0])


if __name__ == "__main__":
    main()
