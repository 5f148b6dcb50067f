"""Helpers for closed-loop tests: short cycles and node processes on a hub."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import can
from cycle_files import write_trapezoid_cycle

from controller.codec import Codec


def write_short_cycle(path: Path, cruise_mps: float = 14.0) -> Path:
    """60 s: 5 s idle, accelerate 20 s, cruise 15 s, brake 15 s, 5 s idle."""
    return write_trapezoid_cycle(path, 5, 20, 15, 15, 5, cruise_mps)


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ecoshift.cli", *args]


def start_controller(url: str, policy: str, out_json: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        cli(
            "controller",
            "-i",
            "remote",
            "-c",
            url,
            "--policy",
            policy,
            "--json",
            str(out_json),
            *extra,
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def run_plant(url: str, cycle: str, out_json: Path, *extra: str, timeout: float = 300) -> dict:
    r = subprocess.run(
        cli(
            "plant",
            "-i",
            "remote",
            "-c",
            url,
            "--cycle",
            cycle,
            "--json",
            str(out_json),
            "--no-progress",
            *extra,
        ),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(out_json.read_text())


def wait_until_listening(plant: subprocess.Popen, url: str, timeout: float = 120) -> None:
    """Block until a plant process waiting for its controller sends its start-up bursts on the
    hub at ``url`` (it repeats them until a controller answers). A controller with
    ``--idle-exit S`` started after this gets frames at once, however long the plant's own
    start-up took on a loaded machine."""
    line = plant.stdout.readline()
    assert line.startswith("ecoshift plant: bus "), line + (plant.stderr.read() or "")
    deadline = time.monotonic() + timeout
    with can.Bus(interface="remote", channel=url) as spy:
        while time.monotonic() < deadline and plant.poll() is None:
            if spy.recv(0.5) is not None:
                return
    raise AssertionError(f"the plant sent nothing within {timeout} s (exit {plant.poll()})")


def start_plant(url: str, cycle: str, out_json: Path, *extra: str) -> subprocess.Popen:
    """``ecoshift plant`` in the background, returned once it listens on the bus."""
    plant = subprocess.Popen(
        cli("plant", "-i", "remote", "-c", url, "--cycle", cycle, "--json", str(out_json),
            "--no-progress", *extra),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wait_until_listening(plant, url)
    return plant


def metrics(plant_json: dict) -> dict:
    (name,) = plant_json["cycles"]
    return plant_json["cycles"][name]


def write_tiny_cycle(path: Path, cruise_mps: float = 10.0) -> Path:
    """20 s for real-time tests: 2 s idle, 8 s accelerate, 5 s cruise, 4 s brake, 1 s idle."""
    return write_trapezoid_cycle(path, 2, 8, 5, 4, 1, cruise_mps)


def wait_for_controlled_periods(url: str, n: int, proc: subprocess.Popen, timeout: float = 90):
    """Count plant periods (CCVS1 triggers) after the controller's first torque-control TSC1.

    Fault-injection tests wait on this instead of a sleep: process start-up (imports, JIT,
    the plant's wait for the controller) takes a different time on every machine.
    """
    codec = Codec.load()
    tsc1_id, trigger_id = codec["TSC1"].frame_id, codec["CCVS1"].frame_id
    in_control, periods = False, 0
    deadline = time.monotonic() + timeout
    with can.Bus(interface="remote", channel=url) as spy:
        while periods < n and time.monotonic() < deadline and proc.poll() is None:
            m = spy.recv(0.5)
            if m is None:
                continue
            if m.arbitration_id == tsc1_id and (m.data[0] & 0x3) == 2:
                in_control = True
            elif m.arbitration_id == trigger_id and in_control:
                periods += 1
    return periods
