"""A scripted stand-in for the controller (SA 0x27), to test and benchmark the plant node.

    python -m plant_sim.scripted_controller -i remote -c ws://127.0.0.1:54701/ --script pattern

It speaks the controller's side of docs/closed_loop.md and nothing else: on every CCVS1 (the
plant's trigger) it sends the commands its script gives for that trigger's index ``k`` — TSC1,
XBR, TC1, then EcoStatus last — and, with ``--repeat``, repeats TSC1 every 10 ms, XBR every
20 ms and TC1 every 50 ms until the next trigger, as the contract asks of a real-time
controller. The commands depend on ``k`` only, never on the plant's state, so two runs that see
the same triggers receive the same commands whatever the clock: that is what the lockstep /
real-time agreement test needs. It is not a controller (no policy, no supervisor).

Scripts:

* ``echo``: TSC1 override disabled, TC1 take no action, EcoStatus Passive (no XBR): the
  plant's own baseline drives, with the full lockstep handshake — the bench's closest thing to
  the closed loop without the real controller.
* ``pattern``: passive for 5 triggers, then a fixed mix of torque control, torque limit,
  XBR braking and up/down/hold shift requests, some infeasible (:func:`pattern_commands`).
* ``gaps``: ``pattern`` with answers that carry no command at all (:func:`gaps_commands`).

``--garbage-at K`` additionally sends, before the K-th answer, frames the plant must refuse
and count (:func:`garbage_frames`). The process prints ``ready`` once the bus is open and exits
after ``--idle-exit`` seconds without a trigger (or when the bus goes away).
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from dataclasses import dataclass

from controller import j1939
from controller.bus import BusError, add_bus_arguments, open_bus
from controller.codec import Codec
from plant_sim.frames import TC1_DOWNSHIFT_1, TC1_HOLD, TC1_UPSHIFT_1

TC1_TAKE_NO_ACTION = 0xFF
POLICY_ID = 0x5C_12_1E_D0
#: Frames of the garbage set that the plant cannot see when it filters by source address
#: (without --log): the unknown-ID frame of another node and the 11-bit frame.
UNFILTERED_GARBAGE = ("foreign_node", "standard_id")


@dataclass(frozen=True)
class Commands:
    """One trigger's answer. ``None`` = that message is not sent."""

    tsc1_mode: int | None
    """EngOverrideCtrlMode: 0 no override, 2 torque control, 3 limit."""
    tsc1_pct: float | None
    """Requested indicated torque (% of the reference torque)."""
    xbr_mode: int | None
    """XBRCtrlMode: 0 off, 1 acceleration control (addition)."""
    xbr_accel_mps2: float | None
    """ExternalAccelerationDemand."""
    tc1_raw: int | None
    """TransRequestedGear raw value (0xF9 up, 0xF7 down, 0xFD hold, 0xFF no action)."""
    eco_mode: int = 0
    """EcoStatus EcoMode: 0 Passive, 1 Active."""


ANNOUNCE = Commands(None, None, None, None, None, eco_mode=0)
"""What a scripted controller sends before its first trigger: EcoStatus, PASSIVE."""
ANNOUNCE_EVERY_S = 0.1


def echo_commands(k: int) -> Commands:
    """No override, every trigger (TSC1 / TC1 / EcoStatus only)."""
    return Commands(0, None, None, None, TC1_TAKE_NO_ACTION, eco_mode=0)


def pattern_commands(k: int) -> Commands:
    """A fixed command sequence by trigger index (10 Hz: ``k`` / 10 is seconds).

    Passive for 5 triggers, then in every 30: torque control on a sine, a torque limit
    (10-13), engine braking plus XBR (16-22), and up/down/hold/no-action shift requests, some
    of them infeasible. Every answer carries TSC1, XBR and TC1, as the contract asks of a
    controller, so the commands of each period are the same in both clocks.
    """
    if k < 5:
        return Commands(0, None, 0, 0.0, TC1_TAKE_NO_ACTION, eco_mode=0)
    phase = k % 30
    if 16 <= phase < 23:  # engine braking plus service brakes, hold the gear
        return Commands(2, 0.0, 1, -0.8, TC1_HOLD, eco_mode=1)
    if 10 <= phase < 14:  # torque limit below the driver's demand
        return Commands(3, 30.0, 0, 0.0, TC1_HOLD, eco_mode=1)
    if k % 12 == 0:
        gear = TC1_UPSHIFT_1
    elif k % 24 == 7:
        gear = TC1_DOWNSHIFT_1
    elif k % 2 == 0:
        gear = TC1_HOLD
    else:
        gear = TC1_TAKE_NO_ACTION
    pct = round(25.0 + 10.0 * math.sin(k / 5.0), 3)
    return Commands(2, pct, 0, 0.0, gear, eco_mode=1)


def gaps_commands(k: int) -> Commands:
    """:func:`pattern_commands`, but triggers 25-27 of every 30 get only the heartbeat (no
    TSC1/XBR/TC1): the plant must fall back to its baseline for those periods. In real time a
    TC1 stays fresh for 150 ms, so only lockstep maps these gaps one-to-one onto periods."""
    if k >= 5 and 25 <= k % 30 < 28:
        return Commands(None, None, None, None, None, eco_mode=1)
    return pattern_commands(k)


SCRIPTS = {"echo": echo_commands, "pattern": pattern_commands, "gaps": gaps_commands}


def garbage_frames(codec: Codec, counter: int) -> dict[str, tuple[int, bytes, bool]]:
    """Frames the plant must refuse: name -> (can_id, data, is_extended)."""
    tsc1_id = codec["TSC1"].frame_id
    good = codec.encode(
        "TSC1", {"EngOverrideCtrlMode": 2, "EngRqedTorque_TorqueLimit": 100.0}, counter=counter
    )
    bad_sum = bytearray(good)
    bad_sum[3] ^= 0x01  # torque byte changed after the checksum was computed
    lay = codec["TSC1"].layout
    cnt = lay.signals[codec["TSC1"].index["TSC1MessageCounter"]]
    raw = int.from_bytes(good, "little") & ~(cnt.mask << cnt.shift) | (9 << cnt.shift)
    xbr = codec.encode("XBR", {"XBRCtrlMode": 1, "ExternalAccelerationDemand": -5.0}, counter=0)
    eec1 = codec.encode("EEC1", {"EngSpeed": 3000.0, "ActualEngPercentTorque": 100.0})
    return {
        "bad_checksum": (tsc1_id, bytes(bad_sum), True),
        "bad_counter": (tsc1_id, raw.to_bytes(8, "little"), True),
        "bad_length": (codec["XBR"].frame_id, xbr[:7], True),
        "foreign_plant_address": (codec["EEC1"].frame_id, eec1, True),
        "unknown_controller_pgn": (j1939.frame_id(6, 0xFF99, j1939.SA_CONTROLLER), bytes(8), True),
        "foreign_node": (j1939.frame_id(6, 0xFECA, 0x42), bytes(8), True),
        "standard_id": (0x123, bytes(8), False),
    }


class CommandEncoder:
    """The frames of a :class:`Commands` answer, with the counters a sender keeps."""

    def __init__(self, codec: Codec | None = None) -> None:
        self.codec = Codec.load() if codec is None else codec
        self.tsc1_counter = 0
        self.xbr_counter = 0
        self.heartbeat = 0
        gear = self.codec["TC1"].layout.signals[self.codec["TC1"].index["TransRequestedGear"]]
        self._tc1_names = {int(raw): str(name) for raw, name in gear.choices.items()}

    def tsc1(self, c: Commands) -> bytes:
        values = {"EngOverrideCtrlMode": c.tsc1_mode}
        if c.tsc1_pct is not None:
            whole = math.floor(c.tsc1_pct)
            values["EngRqedTorque_TorqueLimit"] = whole
            values["EngRqedTorqueHighResolution"] = math.floor((c.tsc1_pct - whole) * 8) / 8
        data = self.codec.encode("TSC1", values, counter=self.tsc1_counter)
        self.tsc1_counter = (self.tsc1_counter + 1) % 8
        return data

    def xbr(self, c: Commands) -> bytes:
        values = {"XBRCtrlMode": c.xbr_mode, "ExternalAccelerationDemand": c.xbr_accel_mps2}
        data = self.codec.encode("XBR", values, counter=self.xbr_counter)
        self.xbr_counter = (self.xbr_counter + 1) % 16
        return data

    def tc1(self, c: Commands) -> bytes:
        name = self._tc1_names.get(c.tc1_raw)
        value = name if name is not None else c.tc1_raw - 125  # a specific gear
        return self.codec.encode("TC1", {"TransRequestedGear": value})

    def status(self, c: Commands) -> bytes:
        values = {
            "EcoMode": c.eco_mode,
            "EcoHeartbeatCounter": self.heartbeat,
            "EcoFaultFlags": 0,
            "EcoPolicyId": POLICY_ID,
            "EcoLastReason": 0,
        }
        self.heartbeat = (self.heartbeat + 1) % 16
        return self.codec.encode("EcoStatus", values)

    def answer(self, c: Commands) -> list[tuple[str, bytes]]:
        """(message, data) in sending order: TSC1, XBR, TC1 (those in the answer), EcoStatus."""
        frames = []
        if c.tsc1_mode is not None:
            frames.append(("TSC1", self.tsc1(c)))
        if c.xbr_mode is not None:
            frames.append(("XBR", self.xbr(c)))
        if c.tc1_raw is not None:
            frames.append(("TC1", self.tc1(c)))
        frames.append(("EcoStatus", self.status(c)))
        return frames


class ScriptedController:
    """Answer triggers on ``port`` from ``script``; see the module doc."""

    def __init__(self, port, script, *, repeat: bool = False, garbage_at: int | None = None):
        self.port = port
        self.script = script
        self.repeat = repeat
        self.garbage_at = garbage_at
        self.codec = Codec.load()
        self.enc = CommandEncoder(self.codec)
        self.triggers = 0
        self.sent = 0
        self._current: Commands | None = None
        self._next = {"TSC1": math.inf, "XBR": math.inf, "TC1": math.inf}
        self._ccvs1_key = self.codec["CCVS1"].frame_id & j1939.PRIORITY_FREE_MASK

    def _send(self, name: str, data: bytes) -> None:
        self.port.send_frame(self.codec[name].frame_id, data)
        self.sent += 1

    def answer(self, k: int) -> None:
        """The answer to trigger ``k``: garbage (if asked), TSC1, XBR, TC1, EcoStatus."""
        if self.garbage_at is not None and k == self.garbage_at:
            for can_id, data, ext in garbage_frames(self.codec, self.enc.tsc1_counter).values():
                if ext:
                    self.port.send_frame(can_id, data)
                else:
                    self._send_std(can_id, data)
        c = self.script(k)
        self._current = c
        now = time.perf_counter()
        for name, data in self.enc.answer(c):
            self._send(name, data)
        self._next["TSC1"] = now + 0.010 if c.tsc1_mode is not None else math.inf
        self._next["XBR"] = now + 0.020 if c.xbr_mode is not None else math.inf
        self._next["TC1"] = now + 0.050 if c.tc1_raw is not None else math.inf

    def _send_std(self, can_id: int, data: bytes) -> None:
        import can

        self.port.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _repeat_due(self, now: float) -> None:
        c = self._current
        if c is None:
            return
        for name, period, encode in (
            ("TSC1", 0.010, self.enc.tsc1),
            ("XBR", 0.020, self.enc.xbr),
            ("TC1", 0.050, self.enc.tc1),
        ):
            if now >= self._next[name]:
                self._send(name, encode(c))
                self._next[name] = max(self._next[name] + period, now)

    def serve(
        self, idle_exit_s: float, startup_timeout_s: float, max_triggers: int | None = None
    ) -> int:
        """Answer until idle (or ``max_triggers``); returns the number of triggers answered."""
        last = time.perf_counter()
        announce_at = last
        while max_triggers is None or self.triggers < max_triggers:
            now = time.perf_counter()
            limit = last + (idle_exit_s if self.triggers else startup_timeout_s)
            if now >= limit:
                return self.triggers
            if not self.triggers and now >= announce_at:
                # as the real controller does: a lockstep plant's start-up bursts carry no
                # trigger, it waits for a controller's EcoStatus (PASSIVE) to start its clock
                self._send("EcoStatus", self.enc.status(ANNOUNCE))
                announce_at = now + ANNOUNCE_EVERY_S
            timeout = limit - now
            if not self.triggers:
                timeout = min(timeout, max(0.0, announce_at - now))
            if self.repeat and self._current is not None:
                timeout = max(0.0, min(timeout, min(self._next.values()) - now))
            msg = self.port.recv(timeout)
            if msg is not None:
                if (
                    msg.is_extended_id
                    and msg.arbitration_id & j1939.PRIORITY_FREE_MASK == self._ccvs1_key
                    and len(msg.data) == 8
                ):
                    self.answer(self.triggers)
                    self.triggers += 1
                    last = time.perf_counter()
                continue
            if self.repeat:
                self._repeat_due(time.perf_counter())
        return self.triggers


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m plant_sim.scripted_controller", description=__doc__.splitlines()[0]
    )
    add_bus_arguments(p)
    p.add_argument("--script", choices=sorted(SCRIPTS), default="echo")
    p.add_argument("--repeat", action="store_true", help="repeat commands between triggers")
    p.add_argument("--garbage-at", type=int, metavar="K", help="send bad frames before answer K")
    p.add_argument("--max-triggers", type=int, metavar="N", help="answer N triggers, then exit")
    p.add_argument("--idle-exit", type=float, default=2.0, metavar="S")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S")
    args = p.parse_args(argv)
    key = 0x00FEF100  # CCVS1 from the engine, any priority
    with open_bus(
        args.interface,
        args.channel,
        args.bitrate,
        can_filters=[{"can_id": key, "can_mask": j1939.PRIORITY_FREE_MASK, "extended": True}],
    ) as port:
        ctl = ScriptedController(
            port, SCRIPTS[args.script], repeat=args.repeat, garbage_at=args.garbage_at
        )
        gc.collect()
        gc.freeze()  # keep collector pauses out of the repeat timing
        print("ready", flush=True)
        try:
            n = ctl.serve(args.idle_exit, args.startup_timeout, args.max_triggers)
        except BusError as exc:
            print(f"bus closed after {ctl.triggers} triggers: {exc}", file=sys.stderr)
            n = ctl.triggers
    print(f"triggers {n} frames {ctl.sent}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
