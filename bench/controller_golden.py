"""Record, or compare against a record, everything the controller chain produces, so a speed-up
can be checked bit-identical against the tree before it.

    PYTHONPATH=OLD_TREE python bench/controller_golden.py record /tmp/g [CYCLES [KEYS]]
    PYTHONPATH=$PWD     python bench/controller_golden.py compare /tmp/g [CYCLES [KEYS]]

Per cycle it keeps the command, the reason, the mode change, obs / mask / action bytes, the
proposal, the whole supervisor state (repr) and the bytes of the four command frames, on three
closed-loop drives on hudds through the codec (C rl_a, onnxruntime rl_b, baseline; CYCLES
each, default 4000, with three watchdog ticks) and on 4000 fuzzed readings per policy (bad
statuses, NaN/inf, stale and negative ages, clock jumps, frame-counter faults, no reference
torque). KEYS: a comma-separated subset of fuzz_c, fuzz_base, c_rl_a, ort_rl_b, baseline.
"""

import math
import pickle
import random
import sys
from pathlib import Path

import numpy as np

from controller import supervisor as sv
from controller.codec import Codec
from controller.command_encoder import CommandEncoder
from controller.pipeline import BaselinePolicy, ControlPipeline, Readings
from plant_sim.pipeline_eval import CodecLink
from plant_sim.vehicle import SingleVehiclePlant


def rec_result(res, pipe, enc):
    cmd = res.command
    frames = (enc.tsc1(cmd), enc.xbr(cmd), enc.tc1(cmd), enc.status(cmd, pipe.model_verified))
    a = res.action
    act = (
        None
        if a is None
        else tuple(np.asarray(getattr(a, f)).tobytes() for f in a.__dataclass_fields__)
    )
    return (
        repr(cmd),
        res.reason,
        res.mode_changed,
        res.obs.tobytes(),
        res.gear_mask.tobytes(),
        act,
        repr(res.proposal),
        repr(pipe.state),
        frames,
    )


def drive(policy, cycle="hudds", limit=None):
    pipe = ControlPipeline(policy)
    link = CodecLink()
    enc = CommandEncoder(Codec.load(), 7)
    plant = SingleVehiclePlant(cycle)
    out = plant.reset()
    rows, n = [], 0
    while not plant.done and (limit is None or n < limit):
        n += 1
        r = link.readings(out, n * 0.1)
        res = pipe.cycle(r)
        rows.append(rec_result(res, pipe, enc))
        if n in (2500, 2501, 2502):  # a watchdog tick now and then (no proposal: hands back)
            rows.append(repr(pipe.tick(link.inputs.readings(n * 0.1 + 0.05))))
        out = plant.step(link.command(res.command, out))
    return rows


ST = list(sv.SignalStatus)


def rand_reading(rng, lo, hi, p_bad=0.08):
    u = rng.random()
    age = rng.choice([0.0, 0.0, 0.0, 0.01, 0.05, 0.2, 0.35, math.inf, -0.1, math.nan])
    if u < p_bad:
        return sv.Reading(
            rng.choice([math.nan, math.inf, -1e9, 1e9, lo - 1, hi + 1]), age, rng.choice(ST)
        )
    if u < 2 * p_bad:
        return sv.Reading(rng.uniform(lo, hi), age, rng.choice(ST[1:]))
    return sv.Reading(rng.uniform(lo, hi), age)


def fuzz(policy, n=4000, seed=1):
    rng = random.Random(seed)
    pipe = ControlPipeline(policy)
    L = pipe.limits
    enc = CommandEncoder(Codec.load(), 3)
    rows = []
    now = 0.0
    base = dict(
        vehicle_speed_kph=(0, 90),
        accel_mps2=(-2, 2),
        accel_pedal_pct=(0, 100),
        brake_pedal_pct=(0, 5),
        brake_switch=(0, 1),
        engine_speed_rpm=(500, 2100),
        driver_demand_pct=(0, 100),
        actual_torque_pct=(0, 100),
        friction_pct=(0, 10),
        current_gear=(1, 10),
        selected_gear=(1, 10),
        shift_in_process=(0, 1),
        output_shaft_speed_rpm=(0, 2000),
        driveline_engaged=(0, 1),
        clutch_slip_pct=(0, 1),
        grade_rad=(-0.05, 0.05),
    )
    for k in range(n):
        good = k % 400 > 50  # long healthy stretches so ACTIVE is entered
        now += rng.choice([0.1, 0.1, 0.1, 0.01, 0.3, 0.0]) if not good else 0.1
        if rng.random() < 0.01 and not good:
            now -= 0.2
        kw = {}
        for name, (lo, hi) in base.items():
            if good and (k % 400 < 300 or rng.random() < 0.97):
                v = rng.uniform(lo, hi)
                if name in ("brake_switch", "shift_in_process"):
                    v = 0.0 if rng.random() < 0.9 else 1.0
                if name in ("driveline_engaged",):
                    v = 1.0
                if name == "brake_pedal_pct":
                    v = 0.0
                if name in ("current_gear", "selected_gear"):
                    v = float(rng.randint(1, 10))
                if name == "output_shaft_speed_rpm":
                    v = (
                        kw["vehicle_speed_kph"].value
                        / 3.6
                        / L.wheel_radius_m
                        * L.final_drive_ratio
                        * 60
                        / (2 * math.pi)
                        if "vehicle_speed_kph" in kw
                        else v
                    )
                kw[name] = sv.Reading(v, 0.0)
            else:
                kw[name] = rand_reading(rng, lo, hi)
        fh = {}
        for p in sv.Pgn:
            if rng.random() < 0.7:
                bad = 0 if good and k % 400 < 300 else 1
                fh[p] = sv.FrameHealth(
                    k * 3 + rng.randint(0, 2),
                    bad * rng.randint(0, 2) * (k // 500),
                    bad * rng.randint(0, 1) * (k // 300),
                    0,
                )
        r = Readings(
            now_s=now,
            reference_torque_nm=2400.0 if good else rng.choice([2400.0, 2400.0, 2400.0, None, 0.0]),
            eco_enable=(k % 400) > 70 and k % 400 < 350
            if rng.random() < 0.98
            else rng.random() < 0.5,
            max_available_pct=rng.choice(
                [
                    None,
                    sv.Reading(rng.uniform(50, 100), 0.0),
                    sv.Reading(math.nan, 0.0, sv.SignalStatus.ERROR),
                ]
            ),
            frame_health=fh,
            foreign_sa_frame=rng.random() < 0.001 and k > 3800,
            send_failed=rng.random() < 0.01 and not good,
            bus_lost=False,
            loop_overrun=rng.random() < 0.002 and not good,
            **kw,
        )
        try:
            res = pipe.cycle(r, run_policy=rng.random() < 0.98)
            rows.append(rec_result(res, pipe, enc))
        except Exception as e:
            rows.append(("exc", type(e).__name__, str(e)))
    return rows


def main() -> None:
    from controller.c_runtime import CPolicy
    from controller.policy import OnnxPolicy

    what, path = sys.argv[1], sys.argv[2]
    limit = int(sys.argv[3]) if len(sys.argv) > 3 else 4000
    jobs = {
        "fuzz_c": lambda: fuzz(CPolicy("policies/rl_a.onnx")),
        "fuzz_base": lambda: fuzz(BaselinePolicy(), seed=2),
        "c_rl_a": lambda: drive(CPolicy("policies/rl_a.onnx"), limit=limit),
        "ort_rl_b": lambda: drive(OnnxPolicy("policies/rl_b.onnx"), limit=limit),
        "baseline": lambda: drive(BaselinePolicy(), limit=limit),
    }
    keys = sys.argv[4].split(",") if len(sys.argv) > 4 else list(jobs)
    data = {k: jobs[k]() for k in keys}
    if what == "record":
        for k, v in data.items():
            Path(f"{path}.{k}").write_bytes(pickle.dumps(v))
        for k, v in data.items():
            modes = {}
            for row in v:
                if isinstance(row, tuple) and len(row) == 9:
                    m = row[0].split("mode=<Mode.")[1].split(":")[0]
                    modes[m] = modes.get(m, 0) + 1
            print(k, len(v), modes)
    else:
        ref = {k: pickle.loads(Path(f"{path}.{k}").read_bytes()) for k in data}
        ok = True
        for k, v in data.items():
            r = ref[k]
            bad = [i for i, (a, b) in enumerate(zip(v, r)) if a != b]
            if bad or len(v) != len(r):
                ok = False
                i = bad[0] if bad else min(len(v), len(r))
                print(f"{k}: {len(bad)} rows differ, first {i}")
                if bad:
                    for x, y in zip(v[i], r[i]):
                        if x != y:
                            print("  new", x)
                            print("  old", y)
            else:
                print(f"{k}: {len(v)} rows identical")
        print("IDENTICAL" if ok else "DIFFERENT")


if __name__ == "__main__":
    main()
