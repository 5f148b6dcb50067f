"""Soak: many consecutive drives against ONE controller process; does anything grow or get lost?

    python bench/soak.py --runs 10 --cycle ftp_hudds --realtime-cycle hudds --out runs/soak

One ``ecoshift controller`` process (started once) serves ``--runs`` lockstep plant runs of
``--cycle`` in a row, then one real-time run of ``--realtime-cycle``. After each run the
controller's RSS, open file descriptors and threads are read from /proc; a listening client on
the hub times every trigger → EcoStatus (cycle time as the bus sees it) and counts every frame
on the bus, and each plant run logs the bus (``--log``), so frames are counted on both sides:
every frame the plant sent must reach the hub (the spy's count), and every frame it sent and
received must be in its log (read back).

Criteria (printed, exit 1 if broken): RSS, FDs and threads flat over the runs (last − first
within 5 MB / 0 / 0), 0 frames lost (hub = plant sent; log = plant sent + received, every run),
0 real-time deadline misses (plant ``late_ticks``), every run completed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can
import numpy as np

from controller.codec import Codec
from plant_sim.fault_matrix import HubProcess, _cli, _env, stop_process


def proc_stats(pid: int) -> dict:
    """RSS (MB), open FDs and threads of a process, from /proc."""
    status = Path(f"/proc/{pid}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {
        "rss_mb": int(fields["VmRSS"].split()[0]) / 1024,
        "fds": len(os.listdir(f"/proc/{pid}/fd")),
        "threads": int(fields["Threads"]),
    }


class Spy(threading.Thread):
    """Counts the plant's frames on the hub (any SA but the controller's 0x27) and times
    trigger → EcoStatus."""

    def __init__(self, url: str):
        super().__init__(daemon=True, name="soak-spy")
        codec = Codec.load()
        self.trigger = codec["CCVS1"].frame_id
        self.status = codec["EcoStatus"].frame_id
        self.url = url
        self.frames = 0
        self.cycle_ms: list[float] = []
        self.unanswered = 0
        """Triggers the next trigger overtook before any EcoStatus came (a missed deadline in
        real time; in lockstep only an answer later than the plant's ``--command-timeout``,
        0.5 s, after which the plant goes on without it)."""
        self._t_trigger: float | None = None
        self._halt = threading.Event()
        self.ready = threading.Event()
        self.announced = threading.Event()

    def take(self) -> tuple[int, list[float], int]:
        n, c, u = self.frames, self.cycle_ms, self.unanswered
        self.frames, self.cycle_ms, self.unanswered = 0, [], 0
        self._t_trigger = None
        return n, c, u

    def run(self) -> None:
        with can.Bus(interface="remote", channel=self.url) as bus:
            self.ready.set()
            while not self._halt.is_set():
                m = bus.recv(0.1)
                if m is None:
                    continue
                if (m.arbitration_id & 0xFF) != 0x27:
                    self.frames += 1
                now = time.perf_counter()
                if m.arbitration_id == self.status:
                    self.announced.set()
                if m.arbitration_id == self.trigger:
                    if self._t_trigger is not None:
                        self.unanswered += 1
                    self._t_trigger = now
                elif m.arbitration_id == self.status and self._t_trigger is not None:
                    self.cycle_ms.append((now - self._t_trigger) * 1e3)
                    self._t_trigger = None

    def stop(self) -> None:
        self._halt.set()
        self.join(5)


def run_plant(url: str, cycle: str, out: Path, realtime: bool) -> dict:
    log = out.with_suffix(".blf")
    cmd = _cli(
        "plant", "-i", "remote", "-c", url, "--cycle", cycle, "--json", str(out),
        "--log", str(log), "--wait-for-controller", "60", "--no-progress",
    )  # fmt: skip
    if realtime:
        cmd.append("--realtime")
    with out.with_suffix(".out").open("w") as fh:
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env()).returncode
    p = json.loads(out.read_text())
    bus = p["bus"]
    logged = sum(1 for _ in can.LogReader(str(log)))
    log.unlink()  # the soak's own log; counted, not kept (hundreds of MB over the runs)
    return {
        "exit": rc,
        "completed": bus["completed"],
        "plant_sent": bus["frames_sent"],
        "plant_frames": bus["frames_sent"] + bus["frames_received"],
        "plant_logged": bus["frames_logged"],
        "log_frames": logged,
        "late_ticks": bus.get("late_ticks", 0),
        "max_lateness_ms": 1e3 * bus.get("max_lateness_s", 0.0),
        "mpg": next(iter(p["cycles"].values()))["mpg"],
        "wall_s": bus["wall_time_s"],
    }


PERIOD_MS = 100.0
RSS_FLAT_MB = 2.0
"""RSS may differ by this much between the first and the last lockstep run: allocator noise,
not growth (the list-based latency record grew 3.2 MB a drive)."""


def table(rows: list[dict]) -> str:
    """The per-run Markdown table (docs/reliability.md)."""
    lines = [
        "| run | completed | wall s | MPG | plant frames sent / on hub | sent + received / in log "
        "| cycle ms p50 / p99 / max | answers > 100 ms / unanswered | late ticks "
        "| RSS MB | FDs | threads |",
        "|" + "---|" * 12,
    ]
    first = rows[0]
    lines.append(
        f"| controller up, before run 1 | | | | | | | | | {first['rss_mb']:.1f} | {first['fds']} "
        f"| {first['threads']} |"
    )
    for r in rows[1:]:
        rt = "real" in r["run"]
        lines.append(
            f"| {r['run']} | {'yes' if r['completed'] else 'NO'} | {r['wall_s']:.0f} "
            f"| {r['mpg']:.2f} "
            f"| {r['plant_sent']} / {r['spy_frames']} | {r['plant_frames']} / {r['log_frames']} "
            f"| {r['cycle_ms_p50']:.2f} / {r['cycle_ms_p99']:.2f} / {r['cycle_ms_max']:.1f} "
            f"| {r.get('over_period', 0)} / {r.get('unanswered', 0)} "
            f"| {r['late_ticks'] if rt else '—'} | {r['rss_mb']:.1f} "
            f"| {r['fds']} | {r['threads']} |"
        )
    return "\n".join(lines)


def judge(rows: list[dict], planned: int) -> list[tuple[bool, str]]:
    """One (passed, line) per criterion, per run where it is per run."""
    runs = rows[1:]
    lock = [r for r in runs if "lockstep" in r["run"]]
    out = [(len(runs) == planned, f"runs: {len(runs)} of {planned} ran")]
    for r in runs:
        out.append(
            (bool(r["completed"]) and r["exit"] == 0, f"{r['run']}: completed, exit {r['exit']}")
        )
        hub_ok = r["spy_frames"] == r["plant_sent"]
        log_ok = r["plant_frames"] == r["log_frames"] == r["plant_logged"]
        out.append(
            (
                hub_ok and log_ok,
                f"{r['run']}: frames lost 0 (plant sent {r['plant_sent']}, on hub "
                f"{r['spy_frames']}; sent + received {r['plant_frames']}, logged "
                f"{r['plant_logged']}, read back {r['log_frames']})",
            )
        )
        if "real" in r["run"]:
            over, un = r.get("over_period", 0), r.get("unanswered", 0)
            out.append(
                (
                    r["late_ticks"] == 0 and over == 0 and un == 0,
                    f"{r['run']}: deadline misses 0 (plant ticks > 10 ms late {r['late_ticks']}, "
                    f"max lateness {r['max_lateness_ms']:.1f} ms; controller answers > "
                    f"{PERIOD_MS:.0f} ms {over}, triggers unanswered {un})",
                )
            )
    if len(lock) >= 2:
        a, b = lock[0], lock[-1]
        rss = np.array([r["rss_mb"] for r in lock])
        slope = float(np.polyfit(np.arange(len(rss)), rss, 1)[0])
        out.append(
            (
                b["rss_mb"] - a["rss_mb"] <= RSS_FLAT_MB,
                f"RSS flat: {a['rss_mb']:.1f} MB after lockstep run 1, {b['rss_mb']:.1f} MB after "
                f"run {len(lock)} ({b['rss_mb'] - a['rss_mb']:+.1f} MB, fit {slope:+.2f} MB/run; "
                f"limit {RSS_FLAT_MB:g} MB)",
            )
        )
        for key in ("fds", "threads"):
            vals = sorted({r[key] for r in lock})
            out.append((len(vals) == 1, f"{key} flat: {vals} over {len(lock)} lockstep runs"))
    else:
        out.append((False, "growth: fewer than 2 lockstep runs, not judged"))
    return out


def report(rows: list[dict], planned: int, out: Path) -> int:
    """Write table.md and verdicts.txt; print them; 1 if any criterion failed."""
    t = table(rows)
    verdicts = judge(rows, planned)
    text = "\n".join(f"{'PASS' if ok else 'FAIL'}: {line}" for ok, line in verdicts)
    (out / "table.md").write_text(t + "\n")
    (out / "verdicts.txt").write_text(text + "\n")
    print(t)
    print(text)
    return 0 if all(ok for ok, _ in verdicts) else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--cycle", default="ftp_hudds")
    ap.add_argument("--realtime-cycle", default="hudds", help="'' to skip the real-time run")
    ap.add_argument("--policy", default="baseline")
    ap.add_argument("--out", type=Path, default=Path("runs/soak"))
    ap.add_argument("--report", action="store_true", help="judge OUT/soak.json again, run nothing")
    args = ap.parse_args(argv)
    planned = args.runs + bool(args.realtime_cycle)
    if args.report:
        return report(json.loads((args.out / "soak.json").read_text()), planned, args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    hub = HubProcess().start()
    spy = Spy(hub.url)
    spy.start()
    spy.ready.wait(10)
    ctl_out = (args.out / "controller.out").open("w")
    ctl = subprocess.Popen(
        _cli(
            "controller", "-i", "remote", "-c", hub.url, "--policy", args.policy,
            "--json", str(args.out / "controller.json"), "--idle-exit", "600",
        ),
        stdout=ctl_out, stderr=subprocess.STDOUT, env=_env(),
    )  # fmt: skip
    rows = []
    plan = [(args.cycle, False)] * args.runs
    if args.realtime_cycle:
        plan.append((args.realtime_cycle, True))
    try:
        spy.announced.wait(120)  # the controller is up (imports done, bus open)
        rows.append({"run": "start", **proc_stats(ctl.pid)})
        for i, (cycle, rt) in enumerate(plan):
            spy.take()
            r = run_plant(hub.url, cycle, args.out / f"run{i}.json", rt)
            time.sleep(0.5)  # the last frames in flight reach the spy
            n, cyc, unanswered = spy.take()
            c = np.asarray(cyc) if cyc else np.zeros(1)
            row = {
                "run": f"{i + 1} {cycle} {'real time' if rt else 'lockstep'}",
                **r,
                "spy_frames": n,
                "cycle_ms_p50": float(np.percentile(c, 50)),
                "cycle_ms_p99": float(np.percentile(c, 99)),
                "cycle_ms_max": float(c.max()),
                "over_period": int((c > PERIOD_MS).sum()) if cyc else 0,
                "unanswered": unanswered,
                **proc_stats(ctl.pid),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
            (args.out / "soak.json").write_text(json.dumps(rows, indent=2))
            if ctl.poll() is not None:
                print(f"controller exited early ({ctl.returncode})", file=sys.stderr)
                break
    finally:
        stop_process(ctl)
        ctl_out.close()
        spy.stop()
        hub.stop()
    return report(rows, planned, args.out)


if __name__ == "__main__":
    sys.exit(main())
