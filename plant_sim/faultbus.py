"""``ecoshift faultbus``: a fault-injecting relay between two CAN buses (a HIL test tool).

Put the plant on bus A and the controller on bus B (two hubs, two vcans, or one of each) and
start the relay between them: every frame is forwarded to the other side through a seeded
:class:`~plant_sim.fault_plan.FaultPlan` (drop, delay, duplicate, reorder, bit flips, DLC
truncation, burst outages, babbling floods; each limited to IDs and a direction). Plant and
controller run unchanged; they only see a worse bus.

Nothing is lost silently: every injected fault is one line of the fault log (``--fault-log``,
CSV), the summary counts frames received, sent, failed, held and every fault per direction, and
``balance`` is 0 when the counts add up. A side whose bus goes away (a hub restarted) is reopened
every 0.2 s; frames that could not be sent meanwhile are counted as ``send_failed``.

Not ECU code: it lives in plant_sim (the test side) and never in controller/.
"""

from __future__ import annotations

import argparse
import csv
import heapq
import itertools
import json
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import can

from controller.bus import BusError, open_bus
from plant_sim.fault_plan import (
    FaultEvent,
    FaultInjector,
    FaultPlan,
    FaultPlanError,
    Frame,
    counts,
    load_plan,
    parse_fault_spec,
)

REOPEN_EVERY_S = 0.2
POLL_S = 0.002


def message_names() -> dict[str, int]:
    """DBC message name -> frame ID, so plans can say ``ids=TSC1+TC1``."""
    from controller.codec import Codec

    codec = Codec.load()
    return {name: m.frame_id for name, m in codec.messages.items()}


class Side:
    """One bus of the relay; reopened after a transport failure (a hub restart)."""

    def __init__(self, name: str, interface: str | None, channel: str | None):
        self.name = name
        self.interface = interface
        self.channel = channel
        self.port = open_bus(interface, channel)
        self.description = self.port.config.describe()
        self.lock = threading.Lock()
        self.generation = 0
        self.reopens = 0
        self.down_since: float | None = None
        self.failures = 0

    def describe(self) -> str:
        return self.description

    def broken(self, generation: int) -> None:
        """The port of ``generation`` failed: drop it (once) so :meth:`ensure` reopens it."""
        with self.lock:
            if generation != self.generation or self.port is None:
                return
            self.failures += 1
            self.port.shutdown()
            self.port = None
            self.down_since = time.monotonic()

    def ensure(self) -> tuple[object | None, int]:
        """The current port (reopening it if due) and its generation; None while down."""
        with self.lock:
            if self.port is None and time.monotonic() - self.down_since >= REOPEN_EVERY_S:
                self.down_since = time.monotonic()
                try:
                    self.port = open_bus(self.interface, self.channel)
                    self.generation += 1
                    self.reopens += 1
                except BusError:
                    pass
            return self.port, self.generation

    def close(self) -> None:
        with self.lock:
            if self.port is not None:
                self.port.shutdown()
                self.port = None


def to_frame(msg: can.Message) -> Frame:
    return Frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_fd)


def to_message(f: Frame) -> can.Message:
    return can.Message(
        arbitration_id=f.can_id,
        data=f.data,
        is_extended_id=f.is_extended_id,
        is_fd=f.is_fd and len(f.data) > 8,
    )


class Relay:
    """Two direction threads (A→B, B→A), each: receive, apply the plan, release when due."""

    def __init__(
        self,
        a: Side,
        b: Side,
        plan: FaultPlan,
        events: queue.Queue | None = None,
        t0_direction: str = "any",
    ):
        self.t0_direction = t0_direction
        """Which direction's first frame starts the fault clock: ``any``, ``a2b`` or ``b2a``
        (e.g. ``a2b`` with the plant on A: faults are timed from the drive's start, not from
        a controller announcing itself before the plant runs)."""
        self.sides = {"a": a, "b": b}
        self.plan = plan
        self.injectors = {d: FaultInjector(plan, d) for d in ("a2b", "b2a")}
        self.events: queue.Queue = events if events is not None else queue.Queue()
        self.stop_event = threading.Event()
        self.t0: float | None = None
        self.t0_wall: float | None = None
        """Wall time (time.time()) of the relay's t = 0, to line faults up with node logs."""
        self._t0_lock = threading.Lock()
        self.last_frame = time.monotonic()
        self._threads: list[threading.Thread] = []
        self.errors: list[str] = []

    def clock(self, now: float) -> float:
        """Seconds since the fault clock started (see ``t0_direction``)."""
        if self.t0 is None:
            with self._t0_lock:
                if self.t0 is None:
                    self.t0 = now
                    self.t0_wall = time.time() - (time.monotonic() - now)
        return now - self.t0

    def start(self) -> Relay:
        for d in ("a2b", "b2a"):
            t = threading.Thread(target=self._run, args=(d,), name=f"faultbus-{d}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _send(self, dst: Side, inj: FaultInjector, frame: Frame) -> None:
        port, gen = dst.ensure()
        if port is None:
            inj.stats.send_failed += 1
            return
        try:
            port.send(to_message(frame))
            inj.stats.sent += 1
        except BusError:
            inj.stats.send_failed += 1
            dst.broken(gen)

    def _publish(self, inj: FaultInjector) -> None:
        for ev in inj.take_events():
            self.events.put(ev)

    def _run(self, direction: str) -> None:
        src = self.sides[direction[0]]
        dst = self.sides[direction[2]]
        inj = self.injectors[direction]
        heap: list = []  # (release t, seq, frame): delayed frames, FIFO among equal times
        seq = itertools.count()
        t = 0.0
        try:
            while not self.stop_event.is_set():
                port, gen = src.ensure()
                now = time.monotonic()
                t = self.clock(now) if self.t0 is not None else 0.0
                timeout = POLL_S
                if heap:
                    timeout = max(0.0, min(timeout, heap[0][0] - t))
                msg = None
                if port is None:
                    time.sleep(timeout or POLL_S)
                else:
                    try:
                        msg = port.recv(timeout)
                    except BusError:
                        src.broken(gen)
                now = time.monotonic()
                releases = []
                if msg is not None and not msg.is_error_frame:
                    self.last_frame = now
                    if self.t0 is not None or self.t0_direction in ("any", direction):
                        t = self.clock(now)
                    releases += inj.on_frame(to_frame(msg), t)
                elif self.t0 is not None:
                    t = self.clock(now)
                if self.t0 is not None:
                    releases += inj.tick(t)
                for r in releases:
                    heapq.heappush(heap, (r.t_s, next(seq), r.frame))
                while heap and heap[0][0] <= t:
                    self._send(dst, inj, heapq.heappop(heap)[2])
                inj.stats.queued = len(heap)
                self._publish(inj)
            # shutdown: held and delayed frames are late, never lost
            for r in inj.flush(t):
                heapq.heappush(heap, (r.t_s, next(seq), r.frame))
            while heap:
                self._send(dst, inj, heapq.heappop(heap)[2])
            inj.stats.queued = 0
            self._publish(inj)
        except Exception as exc:  # keep the other direction and the summary alive; report it
            self.errors.append(f"{direction}: {exc!r}")
            self.stop_event.set()

    def stop(self) -> None:
        self.stop_event.set()
        for t in self._threads:
            t.join(5)

    def summary(self) -> dict:
        return {
            "plan": self.plan.describe(),
            "seed": self.plan.seed,
            "t0_wall": self.t0_wall,
            "a": self.sides["a"].describe(),
            "b": self.sides["b"].describe(),
            "directions": counts(self.injectors.values()),
            "reopens": {n: s.reopens for n, s in self.sides.items()},
            "transport_failures": {n: s.failures for n, s in self.sides.items()},
            "errors": self.errors,
        }


class FaultLog:
    """CSV of every injected fault: t_s, direction, kind, can_id, detail."""

    HEADER = ("t_s", "direction", "kind", "can_id", "detail")

    def __init__(self, path: Path | None):
        self.path = path
        self.lines = 0
        self._fh = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = path.open("w", newline="")
            self._csv = csv.writer(self._fh)
            self._csv.writerow(self.HEADER)

    def drain(self, events: queue.Queue) -> None:
        while True:
            try:
                ev: FaultEvent = events.get_nowait()
            except queue.Empty:
                return
            self.lines += 1
            if self._fh is not None:
                self._csv.writerow(
                    (f"{ev.t_s:.6f}", ev.direction, ev.kind, f"0x{ev.can_id:08X}", ev.detail)
                )

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


def format_summary(s: dict) -> str:
    lines = [f"faultbus {s['a']} <-> {s['b']}: {s['plan']} (seed {s['seed']})"]
    for d, c in s["directions"].items():
        faults = ", ".join(f"{k} {v}" for k, v in c["faults"].items()) or "no faults"
        lines.append(
            f"  {d}: received {c['received']}, sent {c['sent']}, send failed {c['send_failed']}, "
            f"pending {c['pending']}; {faults}; balance {c['balance']}"
        )
    if any(s["reopens"].values()):
        lines.append(f"  reopened: {s['reopens']}")
    for e in s["errors"]:
        lines.append(f"  error: {e}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift faultbus",
        description="Relay frames between CAN buses A and B through a seeded fault plan "
        "(drop, delay, duplicate, reorder, bitflip, truncate, outage, babble).",
        epilog="Fault spec: KIND[:key=value,...], e.g. drop:p=0.01,ids=TSC1+TC1,dir=b2a | "
        "delay:delay_ms=5,jitter_ms=10 | outage:duration_ms=300,every_ms=10000,start_ms=5000 | "
        "babble:duration_ms=200,every_ms=5000,rate_hz=2000,babble_id=0x0. Directions: a2b "
        "(A to B), b2a, both. ids: DBC message names or numbers, joined with +.",
    )
    for side in ("a", "b"):
        g = p.add_argument_group(f"bus {side.upper()}")
        g.add_argument(f"--{side}-interface", help="python-can interface (e.g. remote, socketcan)")
        g.add_argument(f"--{side}-channel", required=True, help="channel (e.g. ws://127.0.0.1:N/)")
    p.add_argument("--plan", type=Path, help="JSON fault plan: {seed, faults: [{kind, ...}]}")
    p.add_argument("--fault", action="append", default=[], help="a fault spec (repeatable)")
    p.add_argument("--seed", type=int, help="random seed (overrides the plan's; default 0)")
    p.add_argument("--fault-log", type=Path, help="CSV of every injected fault")
    p.add_argument("--json", type=Path, help="write the summary (counts per direction) here")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument(
        "--t0",
        choices=("any", "a2b", "b2a"),
        default="any",
        help="the fault clock (burst onsets) starts at the first frame of this direction",
    )
    p.add_argument(
        "--idle-exit",
        type=float,
        default=0.0,
        help="stop once no frame arrived for S seconds after the first (default: never)",
    )
    return p


def build_plan(args) -> FaultPlan:
    names = message_names()
    plan = load_plan(args.plan, names) if args.plan else FaultPlan()
    extra = tuple(parse_fault_spec(s, names) for s in args.fault)
    seed = args.seed if args.seed is not None else plan.seed
    return FaultPlan(seed=seed, faults=plan.faults + extra)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        plan = build_plan(args)
    except FaultPlanError as exc:
        print(f"ecoshift faultbus: {exc}", file=sys.stderr)
        return 2
    a = Side("a", args.a_interface, args.a_channel)
    try:
        b = Side("b", args.b_interface, args.b_channel)
    except BusError:
        a.close()
        raise
    log = FaultLog(args.fault_log)
    relay = Relay(a, b, plan, t0_direction=args.t0).start()
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # the first line is machine-readable: scripts wait for it before starting the nodes
    print(f"faultbus relaying {a.describe()} <-> {b.describe()}: {plan.describe()}", flush=True)
    start = time.monotonic()
    try:
        while not stop.is_set() and not relay.stop_event.is_set():
            stop.wait(0.05)
            log.drain(relay.events)
            now = time.monotonic()
            if args.duration is not None and now - start >= args.duration:
                break
            if args.idle_exit and relay.t0 is not None and now - relay.last_frame > args.idle_exit:
                break
    finally:
        relay.stop()
        log.drain(relay.events)
        log.close()
        a.close()
        b.close()
    s = relay.summary()
    s["fault_log_lines"] = log.lines
    print(format_summary(s), flush=True)
    if args.json:
        args.json.write_text(json.dumps(s, indent=2))
    if relay.errors:
        print(f"ecoshift faultbus: relay failed: {relay.errors[0]}", file=sys.stderr)
        return 1
    return 0
