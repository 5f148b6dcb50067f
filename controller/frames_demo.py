"""``ecoshift bus-demo``: two processes exchange J1939 frames over a hub (codec showcase).

Starts a hub on 127.0.0.1 (unless ``-i/-c`` name a bus), starts a *sender* process that plays
the truck's ECUs for a moment (EEC1, EEC2, EBC1, CCVS1, ETC1, ETC2, LFE1, ACCS, EC1 over BAM and
a controller TSC1), plus the things a real bus throws at a decoder: an engine speed that is
"not available", a frame of the wrong length, an unknown ID and a TSC1 with a bad checksum.
This process receives, decodes with the project's codec and prints what it understood and what
it refused, with counts. The closed-loop demo replaces this once plant and controller exist.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

from controller.bus import add_bus_arguments, open_bus
from controller.codec import Codec
from controller.tp import BamReassembler, bam_frames

SHOW = {
    "EEC1": ["EngSpeed", "ActualEngPercentTorque", "DriversDemandEngPercentTorque"],
    "EEC2": ["AccelPedalPos1"],
    "EBC1": ["BrakePedalPos"],
    "CCVS1": ["WheelBasedVehicleSpeed", "BrakeSwitch"],
    "ETC1": ["TransOutputShaftSpeed", "TransShiftInProcess"],
    "ETC2": ["TransCurrentGear", "TransSelectedGear", "TransActualGearRatio"],
    "LFE1": ["EngFuelRate"],
    "ACCS": ["LongitudinalAcceleration"],
    "EC1": ["EngReferenceTorque"],
    "TSC1": ["EngOverrideCtrlMode", "EngRqedTorque_TorqueLimit", "TSC1MessageCounter"],
}
END_ID = 0x18FFFE27  # proprietary "end of demo" marker, not in the DBC: counted as unknown


def demo_frames(codec: Codec) -> list[tuple[int, bytes]]:
    """The frames the sender puts on the bus, in order."""
    f = []

    def add(name, values, counter=None):
        f.append((codec[name].frame_id, codec.encode(name, values, counter=counter)))

    add(
        "EEC1",
        {"EngSpeed": 1350.5, "ActualEngPercentTorque": 42, "DriversDemandEngPercentTorque": 45},
    )
    add("EEC2", {"AccelPedalPos1": 36.4})
    add("EBC1", {"BrakePedalPos": 0.0})
    add("CCVS1", {"WheelBasedVehicleSpeed": 48.25, "BrakeSwitch": "Released"})
    add("ETC1", {"TransOutputShaftSpeed": 1176.0, "TransShiftInProcess": "NotShifting"})
    add("ETC2", {"TransCurrentGear": 7, "TransSelectedGear": 7, "TransActualGearRatio": 1.82})
    add("LFE1", {"EngFuelRate": 21.35})
    add("ACCS", {"LongitudinalAcceleration": 0.42})
    ec1 = codec.encode("EC1", {"EngReferenceTorque": 1200, "EngSpeedAtIdlePoint1": 600})
    f += bam_frames(0xFEE3, ec1, source_address=0x00)
    add(
        "TSC1", {"EngOverrideCtrlMode": "TorqueControl", "EngRqedTorque_TorqueLimit": 40}, counter=0
    )
    # What a decoder must refuse or flag:
    f.append((codec["EEC1"].frame_id, b"\xff\x9b\xa5\xff\xff\xff\xff\xff"))  # speed N/A
    f.append((codec["CCVS1"].frame_id, b"\xff\x00\x30"))  # wrong length
    f.append((0x18FECA00, bytes(8)))  # DM1 from the engine: not in our DBC
    bad = bytearray(
        codec.encode("TSC1", {"EngOverrideCtrlMode": 2, "EngRqedTorque_TorqueLimit": 50}, counter=1)
    )
    bad[3] ^= 0x01  # corrupt the torque byte: checksum no longer matches
    f.append((codec["TSC1"].frame_id, bytes(bad)))
    f.append((END_ID, bytes(8)))
    return f


def _send(args) -> int:
    codec = Codec.load()
    with open_bus(args.interface, args.channel, args.bitrate) as bus:
        time.sleep(0.2)  # let the receiver's subscription settle on the hub
        for can_id, data in demo_frames(codec):
            bus.send_frame(can_id, data)
            time.sleep(0.002)
        time.sleep(0.2)
    return 0


def _fmt_value(v) -> str:
    return (
        "n/a"
        if v is None
        else (f"{v:.3f}".rstrip("0").rstrip(".") if isinstance(v, float) else str(v))
    )


def receive_and_print(
    bus, codec: Codec, expected: int, timeout_s: float = 10.0, sender=None
) -> int:
    """Receive until the end marker; print each frame. Returns the number of frames seen.

    Waits ``timeout_s``, and for as long as the ``sender`` process (a ``Popen``) still runs, up
    to 120 s: a sender that starts slowly on a loaded machine is not a lost frame."""
    tp = BamReassembler()
    seen = 0
    start = time.monotonic()
    deadline = start + timeout_s
    print(f"{'frame':<8} {'ID':<11} decoded")
    while time.monotonic() < deadline or (
        sender is not None and sender.poll() is None and time.monotonic() < start + 120
    ):
        msg = bus.recv(0.5)
        if msg is None:
            continue
        seen += 1
        can_id, data = msg.arbitration_id, bytes(msg.data)
        if tp.is_tp(can_id):
            done = tp.feed(can_id, data, msg.timestamp or time.monotonic())
            if done is None:
                continue
            _pgn, _sa, payload = done
            can_id, data = codec["EC1"].frame_id, payload
        d = codec.decode(can_id, data)
        if d is None:
            print(f"{'-':<8} 0x{can_id:08X} refused: {codec.last_reject} ({len(data)} bytes)")
        else:
            shown = ", ".join(
                f"{n}={_fmt_value(d[n])}"
                + ("" if d[n] is not None else f" [{d.status_of(n).name}]")
                for n in SHOW.get(d.name, [])
            )
            print(f"{d.name:<8} 0x{can_id:08X} {shown}")
        if can_id == END_ID:
            break
    st = codec.stats
    print()
    print(f"frames received: {seen} (expected {expected}); decoded per message: {dict(st.decoded)}")
    print(
        f"refused: unknown IDs {dict((hex(k), v) for k, v in st.unknown_ids.items())}, "
        f"wrong length {dict(st.bad_length)}, bad checksum {dict(st.bad_checksum)}; "
        f"BAM transfers completed {sum(tp.stats.completed.values())}"
    )
    return seen


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="ecoshift bus-demo", description=__doc__.splitlines()[0].replace("``", "")
    )
    add_bus_arguments(p)
    p.add_argument("--send", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.send:
        return _send(args)
    hub = None
    if not args.interface and not args.channel:
        from controller.hub import Hub

        hub = Hub(port=0).start()
        args.interface, args.channel = "remote", hub.url
        print(f"started hub at {hub.url} (no bus given)")
    codec = Codec.load()
    expected = len(demo_frames(codec))
    try:
        with open_bus(args.interface, args.channel, args.bitrate) as bus:
            print(f"bus: {bus.config.describe()}")
            cmd = [
                sys.executable,
                "-m",
                "controller.frames_demo",
                "--send",
                "-i",
                args.interface,
                "-c",
                str(args.channel),
            ]
            sender = subprocess.Popen(cmd)
            seen = receive_and_print(bus, codec, expected, sender=sender)
            rc = sender.wait(30)
    finally:
        if hub is not None:
            hub.stop()
    ok = rc == 0 and seen == expected
    print("demo OK" if ok else f"demo FAILED (sender exit {rc}, {seen}/{expected} frames)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
