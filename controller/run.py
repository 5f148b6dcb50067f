"""``ecoshift controller``: the controller process on the bus.

It decodes the plant's frames (``controller.codec``, EC1 over BAM), runs one control cycle on
every trigger frame (CCVS1, once per control period; ``docs/closed_loop.md``) through
:class:`controller.pipeline.ControlPipeline` (policy → actuation split → safety supervisor),
and sends TSC1, XBR, TC1, the behaviour frames when exploring, and EcoStatus last.

Clock: ages of the inputs are measured on the *control clock*, which advances one control
period per trigger frame. In lockstep that is simulated time; in real time the plant sends the
trigger every period on the wall clock, so it tracks wall time. A wall-clock watchdog covers the
case the clock cannot see, a plant that stops: no trigger for 3 periods (``--watchdog S``) →
the supervisor gets stale inputs and hands back (TSC1 override disabled, TC1 take no action).
A lockstep bench on a loaded host may give a longer watchdog: while its plant stalls, simulated
time stands still, and the plant's own ``--command-timeout`` covers a stalled controller.

Between cycles the last command is repeated at the DBC rates (TSC1 10 ms with a fresh counter,
XBR 20 ms, TC1 50 ms), as a real engine and gearbox expect; in lockstep the plant applies what
it received before our EcoStatus.

Exit codes: 0 after the plant goes quiet (or ``--max-cycles``), 1 when ``--idle-exit S`` passes
without any frame since start-up, 3 on bus loss or repeated send failures (after a hand-back
attempt, with logs flushed and the summary written), 2 on usage errors and on a refused policy
file (unless ``--passive-on-refusal``: then the process runs, PASSIVE, as a vehicle's fail-safe).
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import signal
import sys
import time
from collections import deque
from pathlib import Path

import can
import numpy as np

from controller import j1939
from controller import supervisor as sv
from controller.bus import BusError, add_bus_arguments, open_bus
from controller.bus_inputs import (  # noqa: F401 (re-export)
    PLANT_MESSAGES,
    READING_SIGNALS,
    TRIGGER,
    BusInputs,
    can_filters,
)
from controller.c_runtime import add_runtime_arguments, policy_from_args, runtime_label
from controller.codec import Codec
from controller.command_encoder import GEAR_NAMES, CommandEncoder  # noqa: F401 (re-export)
from controller.pipeline import BaselinePolicy, ControlPipeline, Readings, paper_limits
from controller.policy import PolicyError, resolve_policy_path

LATENCY_BINS_US = (50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000)
#: Percentiles are over the last this many cycles (2.8 h at 10 Hz): a process that runs for
#: days keeps constant memory (the soak found ~1.6 MB per ftp_hudds drive with a list); the
#: histogram and the maxima cover every cycle.
LATENCY_WINDOW = 100_000


class Window:
    """The last ``n`` floats, in one array allocated (and its pages touched) up front.

    Why not ``deque(maxlen=n)``: a deque of Python floats grows by ~32 B a sample until it is
    full (3.2 MB at 10⁵, i.e. over the first 3.5 ftp_hudds drives), which a soak cannot tell from
    a leak; this costs its 0.8 MB at start-up and never grows."""

    def __init__(self, n: int):
        self._a = np.full(n, np.nan)
        self._i = 0
        self._full = False

    def append(self, x: float) -> None:
        self._a[self._i] = x
        self._i += 1
        if self._i == len(self._a):
            self._i, self._full = 0, True

    def __len__(self) -> int:
        return len(self._a) if self._full else self._i

    def values(self) -> np.ndarray:
        """The samples held (order does not matter for percentiles)."""
        return self._a if self._full else self._a[: self._i]


#: The summary keeps the first this many mode transitions (the count is in ``modes``).
MAX_TRANSITIONS = 200


class Controller:
    """The process: bus I/O around one :class:`ControlPipeline`."""

    def __init__(
        self,
        port,
        pipeline: ControlPipeline,
        codec: Codec,
        policy_id: int,
        logger=None,
        period_s: float = 0.1,
    ):
        self.port = port
        self.pipeline = pipeline
        self.codec = codec
        self.inputs = BusInputs(codec)
        self.enc = CommandEncoder(codec, policy_id)
        self.logger = logger
        self.period_s = period_s
        self.cycles = 0
        self.latencies_us = Window(LATENCY_WINDOW)
        self.latency_counts = [0] * (len(LATENCY_BINS_US) + 1)
        self.latency_max_us = 0.0
        self.cpu_max_us = 0.0
        self.cpu_us = Window(LATENCY_WINDOW)
        """CPU time this thread spent on each cycle (pipeline and sends): the wall latency minus
        this is time the OS gave to other processes (on a shared HIL host, not the controller's
        own cost)."""
        self.modes: dict[str, int] = {}
        self.transitions: list[str] = []
        self.command = sv.handback_command(sv.Mode.PASSIVE)
        self.send_failures = 0
        self.sent = 0
        self.last_trigger_wall = None
        self.last_frame_wall = time.monotonic()
        self.handbacks_on_watchdog = 0
        self.watchdog_s = 3 * period_s
        """Wall time without a trigger before :meth:`watchdog` runs (``--watchdog``)."""
        self.watchdog_at_cycle: deque[int] = deque(maxlen=MAX_TRANSITIONS)
        """``cycles`` at each watchdog hand-back (the latest ones): one at the final count is
        the plant stopping at the end of a drive; one followed by more cycles is a stall."""
        self.auth = None
        """A ``controller.secoc.Authenticator``: an EcoAuth after each TSC1/XBR/TC1 group."""
        self.check_envelope = False
        """Check every command against ``sv.command_in_envelope`` (HIL benches: the fault matrix,
        the process fuzz); off by default, it costs a second pass over the inputs per cycle."""
        self.envelope_checked = 0
        self.envelope_violations: list[str] = []
        self.envelope_count = 0

    def _check(
        self, cmd: sv.Command, r: Readings, inputs: sv.SupervisorInputs | None = None
    ) -> None:
        """Count ``cmd`` against the envelope; ``inputs``: the ones the supervisor judged (the
        same as ``supervisor_inputs(r)``, built once per cycle)."""
        if not self.check_envelope:
            return
        if inputs is None:
            inputs = self.pipeline.supervisor_inputs(r)
        self.envelope_checked += 1
        if not sv.command_in_envelope(cmd, inputs, self.pipeline.limits):
            bad = sv.envelope_violations(cmd, inputs, self.pipeline.limits)
            self.envelope_count += 1
            if len(self.envelope_violations) < 5:
                self.envelope_violations.append(f"cycle {self.cycles}: {bad}")

    @property
    def now_s(self) -> float:
        return self.cycles * self.period_s

    def _send(self, frames) -> None:
        if self.auth is not None:
            frames = self.auth.secure(frames)
        msgs = [can.Message(arbitration_id=i, data=d, is_extended_id=True) for i, d in frames]
        try:  # one group: on a hub one write (the plant wakes once, not four times)
            self.port.send_group(msgs)
        except BusError:
            self.send_failures += 1
            raise
        self.sent += len(msgs)
        for msg in msgs if self.logger is not None else ():
            msg.timestamp = time.time()
            self.logger(msg)

    def _commands(self, cmd: sv.Command, action=None) -> list[tuple[int, bytes]]:
        frames = [self.enc.tsc1(cmd), self.enc.xbr(cmd), self.enc.tc1(cmd)]
        if action is not None and getattr(self.pipeline.policy, "explore", False):
            frames += self.enc.behaviour(action)
        frames.append(self.enc.status(cmd, self.pipeline.model_verified))
        return frames

    def run_cycle(self, t_trigger: float) -> None:
        cpu_start = time.thread_time()
        self.cycles += 1
        r = self.inputs.readings(self.now_s)
        res = self.pipeline.cycle(r)
        self.command = res.command
        self._check(res.command, r, res.inputs)
        self.modes[res.command.mode.name] = self.modes.get(res.command.mode.name, 0) + 1
        if (res.mode_changed or self.cycles <= 3) and len(self.transitions) < MAX_TRANSITIONS:
            self.transitions.append(f"cycle {self.cycles}: {res.command.mode.name}: {res.reason}")
        self._send(self._commands(res.command, res.action))
        lat = (time.perf_counter() - t_trigger) * 1e6
        cpu = (time.thread_time() - cpu_start) * 1e6
        self.latencies_us.append(lat)
        self.cpu_us.append(cpu)
        self.latency_counts[bisect.bisect_right(LATENCY_BINS_US, lat)] += 1
        self.latency_max_us = max(self.latency_max_us, lat)
        self.cpu_max_us = max(self.cpu_max_us, cpu)

    def watchdog(self, wall_since_trigger_s: float) -> None:
        """No trigger for too long: age everything by the wall time and let the supervisor act."""
        # ages on the control clock advanced by the wall time without a trigger
        r = self.inputs.readings(self.now_s + wall_since_trigger_s)
        was = self.command.mode
        self.command = self.pipeline.tick(r)
        self._check(self.command, r)
        if self.command.mode is not was:
            self.handbacks_on_watchdog += 1
            self.watchdog_at_cycle.append(self.cycles)
        if self.command.mode is not was and len(self.transitions) < MAX_TRANSITIONS:
            self.transitions.append(
                f"watchdog after {wall_since_trigger_s:.3f} s: {self.command.mode.name}"
            )
        self._send(self._commands(self.command))

    def summary(self) -> dict:
        lat = self.latencies_us.values() if len(self.latencies_us) else np.zeros(1)
        cpu = self.cpu_us.values() if len(self.cpu_us) else np.zeros(1)
        counts = self.latency_counts
        st = self.pipeline.state.stats
        return {
            "controller": getattr(self.pipeline.policy, "name", "policy"),
            "cycles": self.cycles,
            "modes": self.modes,
            "transitions": self.transitions,
            "latency_us": {
                "mean": float(np.mean(lat)),
                "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)),
                "max": self.latency_max_us,
                "histogram": {
                    f"<{b}" if b != math.inf else f">={LATENCY_BINS_US[-1]}": int(c)
                    for b, c in zip((*LATENCY_BINS_US, math.inf), counts)
                },
            },
            "cpu_us": {
                "mean": float(np.mean(cpu)),
                "p50": float(np.percentile(cpu, 50)),
                "p99": float(np.percentile(cpu, 99)),
                "max": self.cpu_max_us,
            },
            "supervisor": {k: getattr(st, k) for k in st.__dataclass_fields__},
            "frames": {
                "received": self.inputs.frames,
                "sent": self.sent,
                "send_failures": self.send_failures,
            },
            "codec": self.codec.stats.as_dict(),
            "bam": {
                "completed": sum(self.inputs.bam.stats.completed.values()),
                "aborted": dict(self.inputs.bam.stats.aborted),
            },
            "foreign_sa_frames": self.inputs.foreign_sa_frames,
            "watchdog_handbacks": self.handbacks_on_watchdog,
            "watchdog_handbacks_mid_run": self.handbacks_on_watchdog
            - sum(1 for c in self.watchdog_at_cycle if c == self.cycles),
            "auth": None if self.auth is None else {"groups": self.auth.groups},
            "envelope": {
                "checked": self.envelope_checked,
                "violations": self.envelope_count,
                "first": self.envelope_violations[:5],
            },
        }

    def loop(
        self,
        max_cycles: int | None,
        idle_exit_s: float,
        repeat: bool = True,
        idle_from_start: bool = False,
    ) -> int:
        """Run until the plant goes quiet, ``max_cycles``, or a bus failure. Returns exit code.

        ``idle_from_start``: the idle time also counts from start-up, so a controller that never
        hears a plant exits (code 1) instead of waiting for ever."""
        tick = 0.010
        self.last_frame_wall = time.monotonic()
        next_repeat = time.monotonic() + tick
        n_repeat = 0
        while True:
            now_wall = time.monotonic()
            timeout = max(0.0, min(next_repeat - now_wall, tick))
            msg = self.port.recv(timeout)
            t_rx = time.perf_counter()
            now_wall = time.monotonic()
            if msg is not None:
                self.last_frame_wall = now_wall
                if self.logger is not None:
                    self.logger(msg)
                name = self.inputs.ingest(msg, self.now_s + self.period_s)
                if name == TRIGGER:
                    self.last_trigger_wall = now_wall
                    _Stop.in_cycle = True
                    try:
                        self.run_cycle(t_rx)
                    finally:
                        _Stop.in_cycle = False
                    if _Stop.pending:
                        raise KeyboardInterrupt
                    if self.command.exit_requested:
                        return 3
                    if max_cycles is not None and self.cycles >= max_cycles:
                        return 0
                    next_repeat = now_wall + tick
                    continue
            if now_wall >= next_repeat:
                n_repeat += 1
                next_repeat = now_wall + tick
                since = (
                    None if self.last_trigger_wall is None else now_wall - self.last_trigger_wall
                )
                if since is not None and since > self.watchdog_s and not self.command.is_handback:
                    self.watchdog(since)
                elif repeat and since is not None and since < 2 * self.period_s:
                    frames = [self.enc.tsc1(self.command)]
                    if n_repeat % 2 == 0:
                        frames.append(self.enc.xbr(self.command))
                    if n_repeat % 5 == 0:
                        frames.append(self.enc.tc1(self.command))
                    self._send(frames)
                elif since is not None and since > self.watchdog_s and n_repeat % 10 == 0:
                    self._send(
                        [
                            self.enc.tsc1(self.command),
                            self.enc.status(self.command, self.pipeline.model_verified),
                        ]
                    )
                elif self.last_trigger_wall is None and n_repeat % 10 == 0:
                    # not started: announce ourselves (passive) so a lockstep plant waits for us
                    self._send([self.enc.status(self.command, self.pipeline.model_verified)])
                if now_wall - self.last_frame_wall > idle_exit_s:
                    if self.last_trigger_wall is not None:
                        return 0
                    if idle_from_start:
                        return 0 if self.inputs.frames else 1


def build_pipeline(args) -> tuple[ControlPipeline, int, str | None]:
    """The pipeline for ``--policy``; a refused policy file gives a passive pipeline and the
    reason (``main`` exits on it unless ``--passive-on-refusal``)."""
    limits = paper_limits() if args.limits == "paper" else sv.Limits()
    if args.policy == "baseline":
        return ControlPipeline(BaselinePolicy(), limits=limits), 0, None
    try:
        pol = policy_from_args(resolve_policy_path(args.policy), args)
    except PolicyError as exc:
        return ControlPipeline(BaselinePolicy(), limits=limits, model_verified=False), 0, str(exc)
    return ControlPipeline(pol, limits=limits), pol.policy_id, None


class _Stop:
    """SIGTERM ends the run between cycles, never inside one: a cycle that has begun sends its
    whole command group and is counted (checked, logged) before the summary is written."""

    in_cycle = False
    pending = False


def _interrupt(signum, frame) -> None:
    if _Stop.in_cycle:
        _Stop.pending = True
        return
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="ecoshift controller", description=__doc__.splitlines()[0].replace("``", "")
    )
    add_bus_arguments(p)
    p.add_argument(
        "--policy", required=True, help="policy file (P.onnx with P.manifest.json) or 'baseline'"
    )
    p.add_argument(
        "--explore", action="store_true", help="sample torque and gear; send the behaviour frames"
    )
    p.add_argument("--seed", type=int, default=0, help="exploration seed")
    add_runtime_arguments(p)
    p.add_argument(
        "--log", type=Path, help="log every frame seen and sent (.blf/.asc/.log/... by suffix)"
    )
    p.add_argument(
        "--json", type=Path, help="write the run summary (modes, latency histogram, counts)"
    )
    p.add_argument("--max-cycles", type=int, default=None, help="stop after N control cycles")
    p.add_argument(
        "--idle-exit",
        type=float,
        default=None,
        metavar="S",
        help="exit after S s without frames, counted from start-up too (exit 1 if no frame "
        "ever came); default: 3 s after the plant goes quiet, waiting for it indefinitely",
    )
    p.add_argument(
        "--watchdog",
        type=float,
        default=None,
        metavar="S",
        help="wall time without a trigger frame before the supervisor ages the inputs by it "
        "and hands back (default: 3 control periods, 0.3 s: a plant that stops). A lockstep "
        "bench may give more: simulated time stands still while its plant stalls",
    )
    p.add_argument(
        "--passive-on-refusal",
        action="store_true",
        help="if the policy file is refused, run PASSIVE (hand-back, no commands) instead of "
        "exiting with code 2: the fail-safe mode for a vehicle (docs/safety.md)",
    )
    p.add_argument(
        "--limits",
        choices=("paper", "partb"),
        default="paper",
        help="supervisor profile: 'paper' (whole cycle, docs/safety.md) or Part B defaults",
    )
    p.add_argument(
        "--tsc1-fold", choices=tuple(j1939.FOLDS), default="da2018", help="TSC1 checksum fold"
    )
    p.add_argument("--no-repeat", action="store_true", help="do not repeat commands between cycles")
    p.add_argument(
        "--key",
        type=Path,
        metavar="FILE",
        help="authenticate TSC1/XBR/TC1 with this key file (an EcoAuth after each group)",
    )
    p.add_argument(
        "--check-envelope",
        action="store_true",
        help="check every command against the supervisor's envelope and count violations "
        "(test benches; costs a second pass over the inputs per cycle)",
    )
    args = p.parse_args(argv)
    if args.idle_exit is not None and not args.idle_exit > 0:
        p.error(f"--idle-exit {args.idle_exit} must be > 0")
    if args.watchdog is not None and not args.watchdog > 0:
        p.error(f"--watchdog {args.watchdog} must be > 0")
    codec = Codec.load(folds={"TSC1": args.tsc1_fold})
    auth = None
    if args.key is not None:
        from controller.secoc import KeyFileError, authenticator_for

        try:
            auth = authenticator_for(args.key, codec)
        except KeyFileError as exc:
            print(f"ecoshift controller: {exc}", file=sys.stderr)
            return 2
    pipeline, policy_id, refused = build_pipeline(args)
    if refused and not args.passive_on_refusal:
        print(f"ecoshift controller: policy refused: {refused}", file=sys.stderr)
        return 2
    if auth is None:  # after the checks that end the run, so a refusal stays one line
        print(
            "ecoshift controller: warning: no --key: commands are sent unauthenticated",
            file=sys.stderr,
        )
    if refused:
        print(f"ecoshift controller: policy refused, staying PASSIVE: {refused}", file=sys.stderr)
    label = f"PASSIVE (refused {args.policy})" if refused else getattr(pipeline.policy, "name", "?")
    period = float(getattr(pipeline.policy, "control_period_s", 0.1))
    logger = can.Logger(str(args.log)) if args.log else None
    port = open_bus(
        args.interface,
        args.channel,
        args.bitrate,
        can_filters=None if logger else can_filters(codec),
    )
    print(
        f"controller: {label} on {port.config.describe()}, period {period} s, "
        f"runtime {runtime_label(pipeline.policy)}",
        flush=True,
    )
    # SIGTERM (a supervisor or test bench stopping us) ends the run like Ctrl-C: hand back,
    # write the summary. SIGINT may be ignored when started in the background by a shell.
    signal.signal(signal.SIGTERM, _interrupt)
    ctl = Controller(port, pipeline, codec, policy_id, logger=logger, period_s=period)
    if args.watchdog is not None:
        ctl.watchdog_s = args.watchdog
    ctl.check_envelope = args.check_envelope
    ctl.auth = auth
    rc = 0
    try:
        rc = ctl.loop(
            args.max_cycles,
            3.0 if args.idle_exit is None else args.idle_exit,
            repeat=not args.no_repeat,
            idle_from_start=args.idle_exit is not None,
        )
        if rc == 1:
            print(
                f"ecoshift controller: no frame in {args.idle_exit:g} s since start-up "
                "(--idle-exit); is the plant on this bus?",
                file=sys.stderr,
            )
        elif rc == 3:
            print(
                "ecoshift controller: bus failure reported by the supervisor, handed back",
                file=sys.stderr,
            )
    except BusError as exc:
        print(f"ecoshift controller: {exc}; handing back and exiting", file=sys.stderr)
        try:
            ctl._send([ctl.enc.tsc1(sv.handback_command(sv.Mode.FALLBACK))] * 5)
        except BusError:
            pass  # the bus is gone; the engine's own TSC1 timeout takes over
        rc = 3
    except KeyboardInterrupt:
        rc = 0
    finally:
        summary = ctl.summary()
        summary["exit_code"] = rc
        summary["runtime"] = getattr(pipeline.policy, "runtime", "python")
        if refused:
            summary["controller"] = label  # never "baseline": nothing drove
            summary["policy_refused"] = refused
        if args.json:
            args.json.write_text(json.dumps(summary, indent=2))
        if logger is not None:
            logger.stop()
        port.shutdown()
    lat = summary["latency_us"]
    print(
        f"controller: {ctl.cycles} cycles, modes {summary['modes']}, "
        f"latency p50 {lat['p50']:.0f} us "
        f"p99 {lat['p99']:.0f} us (own CPU p99 {summary['cpu_us']['p99']:.0f} us), "
        f"frames rx {ctl.inputs.frames} tx {ctl.sent}, exit {rc}",
        flush=True,
    )
    return rc
