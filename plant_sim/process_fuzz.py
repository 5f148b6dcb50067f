"""Fuzz a running ``ecoshift controller`` over the bus, and the log decoder with the same frames.

The driver plays the plant in lockstep on a hub (a real truck's frames from
:class:`~plant_sim.vehicle.SingleVehiclePlant` and the plant's own encoder), answers nothing
itself, and puts ``junk_per_period`` fuzzed frames around the real ones every period: random
IDs, DLCs and payloads, and mutations of that period's real frames (bit flips, a byte replaced,
DLC changed, priority or source address changed). Once the controller has been ACTIVE for 10
periods (at most every ``stale_every`` periods) it stops sending EEC1 and EEC2 for
``stale_periods``, so the controller's inputs go stale and it must hand back. Every frame sent
(real and fuzzed) is also written to a candump log, with some records garbled, and the same log
goes through the log decoder (``canlog``), which must count every bad record.

Criteria (``FuzzResult.failures``): the controller does not crash (exit 0, no traceback); 0
commands outside the supervisor's envelope (its ``--check-envelope`` count); no cycle over the
control period; it leaves ACTIVE in every stale window it entered ACTIVE; the decoder does not
raise and its counts add up (frames + bad records = records written, bad = garbled).

Test-side code (it drives processes): plant_sim, never controller/.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can

from plant_sim.fault_matrix import HubProcess, _cli, _env, stop_process

CONTROLLER_SA = 0x27


class FrameFuzzer:
    """Random frames and mutations of real ones; never with the controller's own address (that
    is a tested fault latch: FAULT for the rest of the run, which would end the test early)."""

    def __init__(self, seed: int, plant_ids: list[int], mutate_share: float = 0.005):
        self.rng = random.Random(seed)
        self.plant_ids = plant_ids
        self.mutate_share = mutate_share
        self.kinds: dict[str, int] = {}

    def _count(self, kind: str) -> None:
        self.kinds[kind] = self.kinds.get(kind, 0) + 1

    def frame(self, real: list[tuple[int, bytes]]) -> can.Message:
        rng = self.rng
        r = rng.random()
        if r < self.mutate_share and real:
            return self._mutate(*rng.choice(real))
        if r < 0.9:
            can_id = rng.randrange(1 << 29)
            if (can_id & 0xFF) == CONTROLLER_SA:
                can_id ^= 0x01
            dlc = rng.choice((0, 3, 8, 8, 8, 12, 64))
            self._count("random_extended")
            return can.Message(
                arbitration_id=can_id, is_extended_id=True, data=rng.randbytes(dlc), is_fd=dlc > 8
            )
        self._count("random_standard")
        return can.Message(
            arbitration_id=rng.randrange(1 << 11),
            is_extended_id=False,
            data=rng.randbytes(rng.randrange(9)),
        )

    def _mutate(self, can_id: int, data: bytes) -> can.Message:
        rng = self.rng
        kind = rng.choice(("bitflip", "byte", "dlc", "priority", "source"))
        data = bytearray(data)
        if kind == "bitflip":
            for b in rng.sample(range(8 * len(data)), rng.randint(1, 3)):
                data[b // 8] ^= 1 << (b % 8)
        elif kind == "byte":
            data[rng.randrange(len(data))] = rng.randrange(256)
        elif kind == "dlc":
            n = rng.choice((0, 1, 4, 7, 12, 64))
            data = (data + bytearray(rng.randbytes(64)))[:n]
        elif kind == "priority":
            can_id = (can_id & 0x03FFFFFF) | (rng.randrange(8) << 26)
        else:
            sa = rng.randrange(256)
            can_id = (can_id & ~0xFF) | (sa if sa != CONTROLLER_SA else 0xFE)
        self._count(f"mutated_{kind}")
        return can.Message(
            arbitration_id=can_id, is_extended_id=True, data=bytes(data), is_fd=len(data) > 8
        )


@dataclass
class FuzzResult:
    fuzzed_frames: int
    real_frames: int
    periods: int
    controller_exit: int | str | None
    controller_stderr_tail: str
    cycles: int
    envelope_checked: int
    envelope_violations: int
    latency_p50_us: float
    latency_p99_us: float
    latency_max_us: float
    over_period: int
    """1 when the slowest cycle took longer than the 100 ms control period (the deadline)."""
    over_20ms: int
    """Cycles slower than 20 ms (the latency histogram's last bin): load, not a miss."""
    active_cycles: int
    stale_windows: int
    stale_entered_active: int
    stale_handed_back: int
    handback_periods: list[int]
    kinds: dict = field(default_factory=dict)
    log_records: int = 0
    log_garbled: int = 0
    decoder: dict = field(default_factory=dict)
    wall_s: float = 0.0
    extra_triggers: int = 0
    """Junk frames the controller took for triggers (mutated CCVS1 copies): cycles of its own."""

    def failures(self) -> list[str]:
        out = []
        if self.controller_exit != 0 or "Traceback" in self.controller_stderr_tail:
            out.append(f"controller exit {self.controller_exit}: {self.controller_stderr_tail}")
        if self.envelope_violations:
            out.append(f"{self.envelope_violations} commands outside the envelope")
        if self.envelope_checked < self.cycles:
            out.append("not every cycle was checked against the envelope")
        if self.over_period:
            out.append(f"{self.over_period} cycles over the control period")
        if self.cycles != self.periods + self.extra_triggers:
            out.append(
                f"{self.cycles} controller cycles for {self.periods + self.extra_triggers} "
                f"triggers ({self.periods} periods + {self.extra_triggers} in the junk)"
            )
        if self.stale_handed_back < self.stale_entered_active:
            out.append(
                f"stayed ACTIVE on stale inputs in "
                f"{self.stale_entered_active - self.stale_handed_back} windows"
            )
        d = self.decoder
        if d.get("error"):
            out.append(f"decoder raised: {d['error']}")
        elif d:
            if d["frames"] + d["bad_records"] != self.log_records:
                out.append(f"decoder lost records: {d}")
            if d["bad_records"] != self.log_garbled:
                out.append(f"decoder counted {d['bad_records']} bad, {self.log_garbled} garbled")
        return out

    def as_dict(self) -> dict:
        return asdict(self)


def _burst(codec, enc, out, k: int, stale: bool) -> list[tuple[str, int, bytes]]:
    from plant_sim.frames import BURST_ORDER

    frames = []
    for name in BURST_ORDER:
        if stale and name in ("EEC1", "EEC2"):
            continue
        if name == "EEC1":
            data = enc.eec1(out, out.nominal_friction_torque_nm)
        elif name == "EEC3":
            data = enc.eec3(enc.friction_pct_on_bus(out.nominal_friction_torque_nm))
        elif name == "EcoSwitches":
            data = enc.eco_switches((out.time_s % 5.0) >= 0.3)  # an edge every 5 s: re-entry
        elif name == "EC1":
            if k % 50 == 0:
                frames += [("EC1", i, d) for i, d in enc.ec1_frames()]
            continue
        else:
            data = enc.encode(name, out)
        frames.append((name, codec[name].frame_id, data))
    return frames


def _is_trigger(codec, msg: can.Message) -> bool:
    """Whether the controller takes ``msg`` for a trigger: it decodes as CCVS1 (the rule of
    ``controller.bus_inputs.BusInputs.ingest``; the fuzzer never uses the controller's address
    and its TP frames are not CCVS1)."""
    d = codec.decode(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
    return d is not None and d.message.layout.name == "CCVS1"


def _garble(line: str, rng: random.Random) -> str:
    """A candump record broken the ways real files break: cut short, bad hex, no separator."""
    kind = rng.randrange(3)
    if kind == 0:  # cut inside the ID (a cut inside the data could still be a valid frame)
        return line[: line.index("#") - 1]
    if kind == 1:
        return line.replace("#", "#Z", 1)
    return line.replace("#", " ", 1)


def run_process_fuzz(
    n_fuzzed: int,
    workdir: Path,
    *,
    junk_per_period: int = 100,
    seed: int = 7,
    cycle: str = "hudds",
    stale_every: int = 100,
    stale_periods: int = 8,
    garble_every: int = 997,
    policy: str = "baseline",
    progress: bool = False,
) -> FuzzResult:
    """Fuzz a controller process with ``n_fuzzed`` frames (see the module doc)."""
    from controller.codec import Codec
    from controller.engine_map import load_engine_map
    from plant_sim.frames import SensorEncoder
    from plant_sim.vehicle import ActuatorCommand, SingleVehiclePlant

    workdir.mkdir(parents=True, exist_ok=True)
    codec = Codec.load()
    enc = SensorEncoder(codec, load_engine_map())
    plant = SingleVehiclePlant(cycle)
    out = plant.reset()
    status_id, tsc1_id = codec["EcoStatus"].frame_id, codec["TSC1"].frame_id
    plant_ids = [codec[n].frame_id for n in ("EEC1", "EEC2", "CCVS1", "EBC1", "ETC1", "ETC2")]
    fuzzer = FrameFuzzer(seed, plant_ids)
    log_rng = random.Random(seed + 1)
    log_path = workdir / "fuzz.log"
    hub = HubProcess().start()
    ctl_json = workdir / "controller.json"
    ctl = subprocess.Popen(
        _cli(
            "controller", "-i", "remote", "-c", hub.url, "--policy", policy,
            "--check-envelope", "--json", str(ctl_json), "--idle-exit", "60",
        ),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
    )  # fmt: skip
    sent_fuzz = sent_real = k = 0
    records = garbled = 0
    modes: list[int] = []
    windows: list[int] = []
    extra_triggers = 0
    t_start = time.monotonic()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_fuzzed, unit="frame", desc="fuzz", mininterval=1.0)
    try:
        with can.Bus(interface="remote", channel=hub.url) as bus, log_path.open("w") as log:
            # wait until the controller announces itself (EcoStatus while not started)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                m = bus.recv(0.5)
                if m is not None and m.arbitration_id == status_id:
                    break
            else:
                raise RuntimeError("the controller never announced itself on the bus")
            while sent_fuzz < n_fuzzed:
                if ctl.poll() is not None:
                    break  # the controller died or left: reported as a crash below
                if plant.done:
                    out = plant.reset()
                # a stale window (no EEC1/EEC2) once the controller has been ACTIVE for 10
                # periods, at most one per ``stale_every`` periods
                if (
                    (not windows or k - windows[-1] >= stale_every)
                    and len(modes) >= 10
                    and all(m == 1 for m in modes[-10:])
                ):
                    windows.append(k)
                stale = bool(windows) and k - windows[-1] < stale_periods
                burst = _burst(codec, enc, out, k, stale)
                real = [(i, d) for _, i, d in burst]
                # mutations of single-frame messages (a broken BAM only delays EC1, which is sent
                # every 50 periods; the controller cannot drive without it)
                pool = [(i, d) for n, i, d in burst if n != "EC1"]
                msgs = [can.Message(arbitration_id=i, data=d) for i, d in real]
                trigger = msgs.pop()  # CCVS1 last, as the plant sends it
                added = min(junk_per_period, n_fuzzed - sent_fuzz)
                triggers = 1  # the period's CCVS1 ...
                for _ in range(added):
                    junk = fuzzer.frame(pool)
                    triggers += _is_trigger(codec, junk)  # ... and any junk that is one too
                    msgs.insert(fuzzer.rng.randrange(len(msgs) + 1), junk)
                    sent_fuzz += 1
                msgs.append(trigger)
                t_log = 1.7e9 + k * 0.1
                for j, m in enumerate(msgs):
                    bus.send(m)
                    m.timestamp = t_log + j * 1e-5
                    line = _candump_line(m)
                    records += 1
                    if records % garble_every == 0:
                        line = _garble(line, log_rng)
                        garbled += 1
                    log.write(line + "\n")
                sent_real += len(real)
                # lockstep: wait for this period's EcoStatus, keep its TSC1. The controller
                # answers every frame it decodes as CCVS1: a mutated copy of the trigger (its
                # priority or a data bit changed) is one more control cycle, so one more
                # EcoStatus before the answer to the real trigger, which comes last
                torque = None
                mode = None
                answers = 0
                deadline = time.monotonic() + 0.5
                while time.monotonic() < deadline:
                    m = bus.recv(max(0.0, deadline - time.monotonic()))
                    if m is None:
                        break
                    if m.arbitration_id == tsc1_id and len(m.data) == 8:
                        d = codec.decode(m.arbitration_id, bytes(m.data))
                        torque = None
                        if d is not None and d["EngOverrideCtrlMode"] == 2:
                            torque = d["EngRqedTorque_TorqueLimit"]
                    elif m.arbitration_id == status_id and len(m.data) == 8:
                        mode = m.data[0] & 0x0F
                        answers += 1
                        if answers >= triggers:
                            break
                extra_triggers += triggers - 1
                modes.append(-1 if mode is None else mode)
                cmd = ActuatorCommand(
                    engine_torque_request_nm=None
                    if torque is None
                    else torque * 12.0 - out.nominal_friction_torque_nm
                )
                out = plant.step(cmd)
                k += 1
                if bar is not None:
                    bar.update(added)
    finally:
        if bar is not None:
            bar.close()
        early_exit = ctl.poll()
        stop_process(ctl)  # SIGTERM: the controller writes its summary
        err = ctl.stderr.read() if ctl.stderr else ""
        hub.stop()
    summary = json.loads(ctl_json.read_text()) if ctl_json.exists() else {}
    lat = summary.get("latency_us", {})
    hist = lat.get("histogram", {})
    handback = []
    entered = 0
    for w in windows:
        if w >= 1 and modes[w - 1] == 1:
            entered += 1
            seg = modes[w : w + stale_periods]
            off = next((i for i, m in enumerate(seg) if m != 1), None)
            if off is not None:
                handback.append(off)
    res = FuzzResult(
        fuzzed_frames=sent_fuzz,
        real_frames=sent_real,
        periods=k,
        controller_exit=ctl.returncode if early_exit is None else f"left early: {early_exit}",
        controller_stderr_tail=(err or "")[-400:],
        cycles=summary.get("cycles", 0),
        envelope_checked=summary.get("envelope", {}).get("checked", 0),
        envelope_violations=summary.get("envelope", {}).get("violations", -1),
        latency_p50_us=lat.get("p50", float("nan")),
        latency_p99_us=lat.get("p99", float("nan")),
        latency_max_us=lat.get("max", float("nan")),
        over_period=int(lat.get("max", 0) > 100_000),
        over_20ms=int(hist.get(">=20000", 0)),
        active_cycles=summary.get("modes", {}).get("ACTIVE", 0),
        stale_windows=len(windows),
        stale_entered_active=entered,
        stale_handed_back=len(handback),
        handback_periods=handback,
        extra_triggers=extra_triggers,
        kinds=dict(sorted(fuzzer.kinds.items())),
        log_records=records,
        log_garbled=garbled,
        wall_s=time.monotonic() - t_start,
    )
    res.decoder = decode_check(log_path)
    (workdir / "fuzz_result.json").write_text(json.dumps(res.as_dict(), indent=2))
    return res


def _candump_line(m: can.Message) -> str:
    """One ``candump -L`` record (what python-can's .log writer produces)."""
    ident = f"{m.arbitration_id:08X}" if m.is_extended_id else f"{m.arbitration_id:03X}"
    sep = "##0" if m.is_fd else "#"
    return f"({m.timestamp:.6f}) can0 {ident}{sep}{bytes(m.data).hex().upper()}"


def decode_check(path: Path) -> dict:
    """The log through ``canlog``; the counts, or the error it raised."""
    from canlog.pipeline import DecodeOptions, decode_logs
    from controller.layout import default_dbc_path

    try:
        s = decode_logs([path], default_dbc_path(), [], DecodeOptions(workers=1))
    except Exception as exc:  # the criterion is "0 crashes": report it, do not hide it
        return {"error": repr(exc)}
    d = s.as_dict()
    wrong = sum(sum(m.wrong_length.values()) for m in s.messages.values())
    return {
        "frames": d["frames"],
        "bad_records": d["bad_records"],
        "decoded_frames": d["decoded_frames"],
        "unknown_frames": d["unknown_frames"],
        "wrong_length_frames": wrong,
        "elapsed_s": d["elapsed_s"],
    }


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1_000_000, help="fuzzed frames (default 10^6)")
    p.add_argument("--junk-per-period", type=int, default=100)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", type=Path, default=Path("runs/process_fuzz"))
    args = p.parse_args(argv)
    res = run_process_fuzz(
        args.frames, args.out, junk_per_period=args.junk_per_period, seed=args.seed, progress=True
    )
    print(json.dumps(res.as_dict(), indent=2))
    bad = res.failures()
    for b in bad:
        print(f"FAILED: {b}", file=sys.stderr)
    return 1 if bad else 0
