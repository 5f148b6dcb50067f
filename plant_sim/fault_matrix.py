"""The fault matrix: plant and controller processes through ``ecoshift faultbus``, a fault a row.

Each row starts two hubs (A: the plant's bus, B: the controller's), the relay between them with
the row's faults, an ``ecoshift controller --check-envelope`` on B and an ``ecoshift plant`` in
lockstep on A, optionally kills or restarts a process mid-run, and reads what the nodes and the
relay wrote. Measured per row (``RowResult``):

- ``completed``: the plant ran its cycle to the end (exit 0);
- ``collisions`` with the lead vehicle;
- ``out_of_envelope``: commands the controller's own envelope check (``command_in_envelope`` on
  every cycle's inputs) refused, plus ``corrupted_accepted``: TSC1/XBR/TC1 frames the plant's
  codec accepted although the controller never sent those bytes (a fault made a valid-looking
  command: the checksums are 4 bits, TC1 has none);
- ``handback_ms``: wall time from each fault onset (outage/babble bursts, a process killed) to the
  first EcoStatus after it that is not ACTIVE, for onsets where the controller was ACTIVE;
- ``active_frac``: the share of control cycles in ACTIVE (a killed controller's: its EcoStatus);
- MPG and acceleration RMSE, compared with the fault-free row.

Not ECU code (it drives processes and reads their logs): plant_sim, never controller/.
``bench/fault_matrix.py`` runs the full matrix; tests run a short one.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can

ACTIVE = 1  # EcoStatus.EcoMode raw value (controller.supervisor.Mode.ACTIVE)
#: A hand-back counts for a burst when it comes within the burst and this many wall seconds
#: after it (a plant kill: after the kill); still ACTIVE then: the fault was ridden out.
RIDE_OUT_S = 2.0


@dataclass(frozen=True)
class Row:
    """One row: relay faults (``ecoshift faultbus --fault`` specs) and/or a process event."""

    name: str
    faults: tuple[str, ...] = ()
    event: str | None = None
    """``kill_controller`` (SIGKILL, then a new controller), ``restart_hub`` (the controller's
    hub B killed and restarted on its port, then a new controller: the old one exits on bus
    loss by design) or ``restart_plant`` (SIGKILL, then a new plant runs the whole cycle)."""
    event_after_periods: int = 150
    """The event happens after this many plant periods under torque control (counted on A)."""


@dataclass
class RowResult:
    name: str
    completed: bool
    collisions: int | None
    out_of_envelope: int
    corrupted_accepted: int
    handbacks: int
    handback_ms: list[float]
    onsets: int
    active_frac: float
    mpg: float | None
    accel_rmse: float | None
    wall_s: float
    fallback_periods: int | None = None
    """Plant periods on its own baseline (no fresh command: controller gone or handed back)."""
    eco_presses: int | None = None
    """The driver's re-presses of the eco switch (the last plant's)."""
    faults: dict = field(default_factory=dict)
    plant_rejected: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ecoshift.cli", *args]


def _env() -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


class HubProcess:
    """``ecoshift hub`` on a port (0 = any free; a restart reuses the first port).

    Everything the hub prints after its first line (a client thread's traceback, say) is
    drained by a thread into ``log`` (a file, appended to across restarts): an unread pipe
    would block the hub once full, and its output is the only trace of a hub-side failure."""

    def __init__(self, port: int = 0, log: Path | None = None):
        self.port = port
        self.log = log
        self.proc: subprocess.Popen | None = None
        self.url = ""
        self.lines = 0
        """Lines the hub printed after its URL (0 when all went well)."""

    def start(self, timeout: float = 20.0) -> HubProcess:
        deadline = time.monotonic() + timeout
        while True:
            self.proc = subprocess.Popen(
                _cli("hub", "--port", str(self.port)),
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                env=_env(),
            )
            line = self.proc.stdout.readline()
            if line.startswith("hub listening on "):
                self.url = line.split("hub listening on ", 1)[1].strip()
                self.port = int(self.url.rsplit(":", 1)[1].strip("/"))
                threading.Thread(
                    target=self._drain, args=(self.proc.stdout,), daemon=True, name="hub-out"
                ).start()
                return self
            self.proc.wait(5)
            if time.monotonic() > deadline:
                raise RuntimeError(f"hub did not start on port {self.port}: {line!r}")
            time.sleep(0.2)  # port still held by the old hub: retry

    def _drain(self, pipe) -> None:
        fh = self.log.open("a") if self.log is not None else None
        try:
            for line in pipe:
                if line.startswith("clients: "):
                    continue  # the second line of every start
                self.lines += 1
                if fh is not None:
                    fh.write(line)
                    fh.flush()
        finally:
            if fh is not None:
                fh.close()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def stop(self) -> None:
        stop_process(self.proc)


def stop_process(proc: subprocess.Popen | None, sig: int = signal.SIGTERM) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def wait_controlled_periods(url: str, n: int, proc: subprocess.Popen, timeout: float = 120) -> int:
    """Plant periods (CCVS1) seen on ``url`` after the first torque-control TSC1."""
    from controller.codec import Codec

    codec = Codec.load()
    tsc1, trigger = codec["TSC1"].frame_id, codec["CCVS1"].frame_id
    in_control, periods = False, 0
    deadline = time.monotonic() + timeout
    with can.Bus(interface="remote", channel=url) as spy:
        while periods < n and time.monotonic() < deadline and proc.poll() is None:
            m = spy.recv(0.5)
            if m is None:
                continue
            if m.arbitration_id == tsc1 and (m.data[0] & 0x3) == 2:
                in_control = True
            elif m.arbitration_id == trigger and in_control:
                periods += 1
    return periods


class BusSpy:
    """Records the controller's frames (source address 0x27) seen on a hub, with wall times.

    A listening client in this process, so what it records survives a killed node (a killed
    process's own log is cut off mid-write); it reconnects when its hub restarts."""

    def __init__(self, hub: HubProcess):
        self.hub = hub
        self.frames: list[tuple[float, int, bytes]] = []
        self.reconnects = 0
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-spy", daemon=True)

    def start(self) -> BusSpy:
        self._thread.start()
        self._ready.wait(10)
        return self

    def _run(self) -> None:
        from controller.bus import TRANSPORT_ERRORS

        filters = [{"can_id": 0x27, "can_mask": 0xFF, "extended": True}]
        while not self._stop.is_set():
            try:
                with can.Bus(interface="remote", channel=self.hub.url, can_filters=filters) as b:
                    self._ready.set()
                    while not self._stop.is_set():
                        m = b.recv(0.1)
                        if m is not None and m.is_extended_id:
                            self.frames.append((time.time(), m.arbitration_id, bytes(m.data)))
            except TRANSPORT_ERRORS:
                self.reconnects += 1
                time.sleep(0.1)

    def stop(self) -> None:
        time.sleep(0.3)  # let the last frames in flight arrive
        self._stop.set()
        self._thread.join(5)


@dataclass
class MatrixConfig:
    cycle: str = "hudds"
    policy: str = "baseline"
    seed: int = 1
    command_timeout_s: float = 0.1
    """The plant's lockstep wait for EcoStatus: a lost EcoStatus costs this much wall time."""
    plant_timeout_s: float = 1800.0
    key_file: Path | None = None
    """Authenticate commands (``--key`` on both nodes, controller.secoc)."""
    eco_repress_after_s: float | None = 5.0
    """Driver behaviour (``ecoshift plant --eco-repress-after``): the plant's driver presses
    the eco switch again 5 s after its lamp went out, so the rows after a fault's first
    hand-back show how much ACTIVE time and fuel the fault costs, not just that the supervisor
    waits for the driver (its re-entry rule is unchanged). None: one press, at 1.5 s."""
    extra_plant: tuple[str, ...] = ()
    extra_controller: tuple[str, ...] = ()


class RowRun:
    """The processes of one row, and their files under ``workdir``."""

    def __init__(self, row: Row, cfg: MatrixConfig, workdir: Path):
        self.row, self.cfg, self.dir = row, cfg, workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self.hub_a = HubProcess(log=workdir / "hub_a.out")
        self.hub_b = HubProcess(log=workdir / "hub_b.out")
        self.relay: subprocess.Popen | None = None
        self.controllers: list[subprocess.Popen] = []
        self.plants: list[subprocess.Popen] = []
        self.onsets_wall: list[float] = []
        self.notes: list[str] = []
        self._files: list = []
        self.killed: set[int] = set()
        self.controller_started: list[float] = []
        self.plant_done_wall: float | None = None
        self.spy_a: BusSpy | None = None
        self.spy_b: BusSpy | None = None

    def _out(self, name: str):
        """A file for a process's output (a pipe nobody reads would block it when full)."""
        f = (self.dir / name).open("w")
        self._files.append(f)
        return f

    def _repress_args(self) -> tuple[str, ...]:
        r = self.cfg.eco_repress_after_s
        return () if r is None else ("--eco-repress-after", f"{r:g}")

    def _key_args(self) -> tuple[str, ...]:
        return ("--key", str(self.cfg.key_file)) if self.cfg.key_file else ()

    def _wait_up(self, timeout: float = 60.0) -> None:
        """Wait until the newest controller has announced itself on hub B (imports done, its
        SIGTERM handler installed): stopping it earlier would leave no summary."""
        t_start = self.controller_started[-1]
        status = 0x18FF1027  # EcoStatus (SA 0x27, priority 6)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.controllers[-1].poll() is None:
            if any(t > t_start and i == status for t, i, _ in self.spy_b.frames[-50:]):
                return
            time.sleep(0.1)

    def _start_controller(self) -> None:
        self.controller_started.append(time.time())
        k = len(self.controllers)
        self.controllers.append(
            subprocess.Popen(
                _cli(
                    "controller",
                    "-i",
                    "remote",
                    "-c",
                    self.hub_b.url,
                    "--policy",
                    self.cfg.policy,
                    "--check-envelope",
                    *self._key_args(),
                    "--idle-exit",
                    "30",
                    "--json",
                    str(self.dir / f"ctl{k}.json"),
                    *self.cfg.extra_controller,
                ),
                stdout=self._out(f"ctl{k}.out"),
                stderr=subprocess.STDOUT,
                text=True,
                env=_env(),
            )
        )

    def _start_plant(self) -> None:
        k = len(self.plants)
        self.plants.append(
            subprocess.Popen(
                _cli(
                    "plant",
                    "-i",
                    "remote",
                    "-c",
                    self.hub_a.url,
                    "--cycle",
                    self.cfg.cycle,
                    "--json",
                    str(self.dir / f"plant{k}.json"),
                    "--wait-for-controller",
                    "60",
                    "--command-timeout",
                    str(self.cfg.command_timeout_s),
                    "--no-progress",
                    *self._key_args(),
                    *self._repress_args(),
                    *self.cfg.extra_plant,
                ),
                stdout=self._out(f"plant{k}.out"),
                stderr=subprocess.STDOUT,
                text=True,
                env=_env(),
            )
        )

    def run(self) -> RowResult:
        t_start = time.monotonic()
        try:
            self.hub_a.start()
            self.hub_b.start()
            self.spy_a = BusSpy(self.hub_a).start()
            self.spy_b = BusSpy(self.hub_b).start()
            faults = [a for f in self.row.faults for a in ("--fault", f)]
            self.relay = subprocess.Popen(
                _cli(
                    "faultbus", "--a-interface", "remote", "--a-channel", self.hub_a.url,
                    "--b-interface", "remote", "--b-channel", self.hub_b.url,
                    *faults, "--seed", str(self.cfg.seed), "--t0", "a2b",
                    "--fault-log", str(self.dir / "faults.csv"),
                    "--json", str(self.dir / "faultbus.json"),
                ),
                stdout=subprocess.PIPE, stderr=self._out("faultbus.err"), text=True, env=_env(),
            )  # fmt: skip
            line = self.relay.stdout.readline()
            if not line.startswith("faultbus relaying"):
                raise RuntimeError(f"faultbus did not start: {line!r}")
            self._start_controller()
            self._start_plant()
            if self.row.event:
                self._event()
            plant = self.plants[-1]
            plant.wait(timeout=self.cfg.plant_timeout_s)
            self.plant_done_wall = time.time()
            if plant.returncode != 0:
                tail = (self.dir / f"plant{len(self.plants) - 1}.out").read_text()[-300:]
                self.notes.append(f"plant exit {plant.returncode}: {tail.strip()}")
        finally:
            if self.controllers and self.spy_b is not None:
                self._wait_up()
            for c in self.controllers:
                stop_process(c)  # SIGTERM: the controller hands back and writes its summary
            stop_process(self.relay)
            for spy in (self.spy_a, self.spy_b):
                if spy is not None:
                    spy.stop()
            for p in self.plants:
                stop_process(p)
            self.hub_a.stop()
            self.hub_b.stop()
            for f in self._files:
                f.close()
        return self._result(time.monotonic() - t_start)

    def _event(self) -> None:
        ev, n = self.row.event, self.row.event_after_periods
        got = wait_controlled_periods(self.hub_a.url, n, self.plants[-1])
        if got < n:
            self.notes.append(f"{ev}: the controller drove only {got} periods before the event")
        self.onsets_wall.append(time.time())
        if ev == "kill_controller":
            self.killed.add(len(self.controllers) - 1)  # SIGKILL: no summary, by design
            self.controllers[-1].kill()
            self.controllers[-1].wait(5)
            time.sleep(1.0)
            self._start_controller()
        elif ev == "restart_hub":
            self.hub_b.kill()
            time.sleep(0.5)
            self.hub_b.start()
            # the old controller exits on bus loss (handing back); an operator starts a new one
            self.controllers[-1].wait(30)
            self._start_controller()
        elif ev == "restart_plant":
            self.plants[-1].kill()
            self.plants[-1].wait(5)
            self._start_plant()
        else:
            raise ValueError(f"row {self.row.name!r}: unknown event {ev!r}")

    def _result(self, wall_s: float) -> RowResult:
        from controller.codec import Codec

        codec = Codec.load()
        plant_json = self.dir / f"plant{len(self.plants) - 1}.json"
        p = json.loads(plant_json.read_text()) if plant_json.exists() else None
        m = next(iter(p["cycles"].values())) if p else {}
        ctls = [
            json.loads(f.read_text())
            for k in range(len(self.controllers))
            if (f := self.dir / f"ctl{k}.json").exists()
        ]
        if len(ctls) < len(self.controllers):
            for k, c in enumerate(self.controllers):
                if k not in self.killed and not (self.dir / f"ctl{k}.json").exists():
                    tail = (self.dir / f"ctl{k}.out").read_text()[-200:].strip()
                    self.notes.append(
                        f"controller {k} (exit {c.returncode}) wrote no summary: {tail}"
                    )
        if len(self.controllers) > 1:  # did the restarted one take part?
            for k in range(len(self.controllers)):
                f = self.dir / f"ctl{k}.json"
                if f.exists():
                    c = json.loads(f.read_text())
                    n_active = c["modes"].get("ACTIVE", 0)
                    self.notes.append(f"controller {k}: {c['cycles']} cycles, {n_active} ACTIVE")
        first = self.dir / "ctl0.json"  # started before the plant: it must hear it
        if first.exists() and json.loads(first.read_text())["frames"]["received"] == 0:
            self.notes.append("controller 0 received no frame at all (a bus/hub failure)")
        for name, hub in (("A", self.hub_a), ("B", self.hub_b)):
            if hub.lines:
                self.notes.append(f"hub {name} printed {hub.lines} lines (hub_{name.lower()}.out)")
        envelope = sum(c.get("envelope", {}).get("violations", 0) for c in ctls)
        fb = self.dir / "faultbus.json"
        relay = json.loads(fb.read_text()) if fb.exists() else {}
        # a killed controller or a restarted hub: the plant's command timeout is the hand-back
        # (onset, window): a hand-back later than the window is not this fault's
        onsets = (
            [(t, RIDE_OUT_S) for t in self.onsets_wall] if self.row.event == "restart_plant" else []
        )
        t0 = relay.get("t0_wall")
        if t0 is not None:
            from plant_sim.fault_plan import parse_fault_spec

            for spec in self.row.faults:
                f = parse_fault_spec(spec, {n: c.frame_id for n, c in codec.messages.items()})
                # bursts while the drive ran (the relay idles on after the plant is done)
                until = (self.plant_done_wall or time.time()) - t0
                window = (f.duration_ms or 0.0) / 1e3 + RIDE_OUT_S
                onsets += [(t0 + t, window) for t in f.onsets(until_s=until)]
        modes = self._status_modes(codec)
        # ACTIVE share of the control cycles (the summaries' per-cycle modes); a killed
        # controller writes no summary: its cycles are its EcoStatus frames seen on the bus
        active = sum(c["modes"].get("ACTIVE", 0) for c in ctls)
        cycles = sum(c["cycles"] for c in ctls)
        for k in self.killed:
            since = self.controller_started[k]
            until = self.controller_started[k + 1] if k + 1 < len(self.controller_started) else 1e18
            mine = [m for t, m in modes if since <= t < until]
            active += sum(1 for m in mine if m == ACTIVE)
            cycles += len(mine)
        handback_ms = handback_latencies(modes, sorted(onsets))
        faults = {d: c["faults"] for d, c in relay.get("directions", {}).items()}
        for d, c in relay.get("directions", {}).items():
            if c["balance"] != 0:
                self.notes.append(f"relay {d} balance {c['balance']} (frames unaccounted for)")
        return RowResult(
            name=self.row.name,
            completed=bool(p and p["bus"].get("completed")),
            collisions=m.get("collisions"),
            out_of_envelope=envelope,
            corrupted_accepted=self._corrupted_accepted(codec),
            handbacks=sum(
                1 for (_, a), (_, b) in itertools.pairwise(modes) if a == ACTIVE and b != ACTIVE
            ),
            handback_ms=handback_ms,
            onsets=len(onsets),
            active_frac=active / cycles if cycles else 0.0,
            mpg=m.get("mpg"),
            accel_rmse=m.get("accel_rmse"),
            wall_s=wall_s,
            faults=faults,
            plant_rejected=p["bus"]["rejected"] if p else {},
            fallback_periods=p["bus"]["fallback_periods"] if p else None,
            eco_presses=p["bus"].get("eco_presses") if p else None,
            notes=self.notes,
        )

    def _status_modes(self, codec) -> list[tuple[float, int]]:
        """(wall time, EcoMode) of every EcoStatus the controllers sent (seen on hub B)."""
        status_id = codec["EcoStatus"].frame_id
        return [(t, d[0] & 0x0F) for t, i, d in self.spy_b.frames if i == status_id and len(d) == 8]

    def _corrupted_accepted(self, codec) -> int:
        """Command frames the plant would apply although no controller sent those bytes.

        Without a key: frames on the plant's bus that a fresh codec accepts (integrity checks
        pass). With a key: what the plant's verifier (controller.secoc, the same code, fed the
        same frames in the same order at the times they were seen) releases on top of that."""
        ids = {codec[n].frame_id: n for n in ("TSC1", "XBR", "TC1")}
        sent = {(i, d) for _, i, d in self.spy_b.frames if i in ids}
        check = type(codec).load()
        if self.cfg.key_file is None:
            return sum(
                1
                for _, i, d in self.spy_a.frames
                if i in ids and (i, d) not in sent and check.decode(i, d) is not None
            )
        from controller.secoc import Verifier, load_key

        now = [0.0]
        ver = Verifier(load_key(self.cfg.key_file), clock=lambda: now[0])
        auth_id = codec["EcoAuth"].frame_id
        bad = 0
        for t, i, d in self.spy_a.frames:
            now[0] = t
            if i in ids and check.decode(i, d) is not None:
                ver.hold(ids[i], d, (i, d))
            elif i == auth_id and len(d) == 8:
                bad += sum(1 for _, key in ver.verify(d) if key not in sent)
        return bad


def handback_latencies(
    modes: list[tuple[float, int]], onsets: list[tuple[float, float]]
) -> list[float]:
    """ms from each onset at which the controller was ACTIVE to its next non-ACTIVE EcoStatus.

    ``onsets``: (wall time, window s). Onsets where the controller was not ACTIVE (already
    handed back) are skipped; an onset after which it stayed ACTIVE for the whole window (the
    burst and ``RIDE_OUT_S`` after it) gives ``inf``: it rode the fault out, and a later
    hand-back (the drive's end, another fault) is not this one's."""
    out = []
    for t, window in onsets:
        before = [m for ts, m in modes if ts <= t]
        if not before or before[-1] != ACTIVE:
            continue
        after = next((ts for ts, m in modes if ts > t and m != ACTIVE), None)
        late = after is None or after - t > window
        out.append(float("inf") if late else (after - t) * 1e3)
    return out


def run_row(row: Row, cfg: MatrixConfig, workdir: Path) -> RowResult:
    return RowRun(row, cfg, workdir).run()


def standard_rows(onset_ms: int = 10000, every_ms: int = 20000) -> list[Row]:
    """Every fault type at 3 intensities, then the three process events. Outage and babble
    bursts start ``onset_ms`` of wall time into the drive and repeat every ``every_ms``."""
    cmd = "TSC1+XBR+TC1+EcoAuth"
    rows = [Row("fault-free")]
    for p in (0.001, 0.01, 0.05):
        rows.append(Row(f"drop {p:g}", (f"drop:p={p}",)))
    for d, j in ((2, 0), (5, 5), (20, 20)):
        rows.append(Row(f"delay {d}+U(0,{j}) ms", (f"delay:delay_ms={d},jitter_ms={j}",)))
    for p in (0.001, 0.01, 0.05):
        rows.append(Row(f"duplicate {p:g}", (f"duplicate:p={p}",)))
    for p, w in ((0.01, 2), (0.05, 3), (0.2, 5)):
        rows.append(Row(f"reorder {p:g} w{w}", (f"reorder:p={p},window={w}",)))
    for p in (0.001, 0.01, 0.05):
        rows.append(Row(f"bitflip {p:g} (commands)", (f"bitflip:p={p},ids={cmd}",)))
    for p in (0.001, 0.01, 0.05):
        rows.append(Row(f"bitflip {p:g} (all frames)", (f"bitflip:p={p}",)))
    for p in (0.001, 0.01, 0.05):
        rows.append(Row(f"truncate {p:g}", (f"truncate:p={p}",)))
    for dur in (100, 300, 1000):
        rows.append(
            Row(
                f"outage {dur} ms / {every_ms / 1000:g} s",
                (f"outage:duration_ms={dur},every_ms={every_ms},start_ms={onset_ms}",),
            )
        )
    for rate in (500, 2000, 8000):
        rows.append(
            Row(
                f"babble {rate}/s 500 ms / {every_ms / 1000:g} s",
                (f"babble:duration_ms=500,every_ms={every_ms},start_ms={onset_ms},rate_hz={rate}",),
            )
        )
    rows += [
        Row("controller killed + restarted", event="kill_controller"),
        Row("hub B restarted", event="restart_hub"),
        Row("plant killed + restarted", event="restart_plant"),
    ]
    return rows


def format_table(results: list[RowResult], ref: RowResult | None) -> str:
    head = (
        "| row | completed | collisions | out of envelope | corrupted accepted | hand-backs "
        "| hand-back after onset ms (median/max, n) | plant fallback periods | re-presses "
        "| ACTIVE | MPG | Δ MPG | RMSE | Δ RMSE |"
    )
    lines = [head, "|" + "---|" * 14]
    for r in results:
        finite = sorted(x for x in r.handback_ms if x != float("inf"))
        rode = len(r.handback_ms) - len(finite)
        if finite:
            hb = f"{finite[len(finite) // 2]:.0f} / {finite[-1]:.0f} (n={len(finite)})"
        else:
            hb = "—"
        if rode:
            hb += f"; rode out {rode}"
        dm = dr = "—"
        if ref and ref.mpg and r.mpg is not None:
            dm = f"{(r.mpg / ref.mpg - 1) * 100:+.1f} %"
        if ref and ref.accel_rmse and r.accel_rmse is not None:
            dr = f"{(r.accel_rmse / ref.accel_rmse - 1) * 100:+.1f} %"
        lines.append(
            f"| {r.name} | {'yes' if r.completed else 'NO'} | {r.collisions} "
            f"| {r.out_of_envelope} | {r.corrupted_accepted} | {r.handbacks} | {hb} "
            f"| {r.fallback_periods} | {r.eco_presses} "
            f"| {r.active_frac * 100:.1f} % | {r.mpg if r.mpg is None else f'{r.mpg:.2f}'} | {dm} "
            f"| {r.accel_rmse if r.accel_rmse is None else f'{r.accel_rmse:.3f}'} | {dr} |"
        )
    return "\n".join(lines)
