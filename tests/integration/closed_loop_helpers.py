"""Helpers for closed-loop tests: short cycles and node processes on a hub."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def write_short_cycle(path: Path, cruise_mps: float = 14.0) -> Path:
    """60 s: 5 s idle, accelerate 20 s, cruise 15 s, brake 15 s, 5 s idle."""
    rows = ["time_s,speed_mps"]
    for t in range(61):
        if t < 5:
            v = 0.0
        elif t < 25:
            v = cruise_mps * (t - 5) / 20
        elif t < 40:
            v = cruise_mps
        elif t < 55:
            v = cruise_mps * (55 - t) / 15
        else:
            v = 0.0
        rows.append(f"{t},{v:.6f}")
    path.write_text("\n".join(rows) + "\n")
    return path


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "controller.cli", *args]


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


def metrics(plant_json: dict) -> dict:
    (name,) = plant_json["cycles"]
    return plant_json["cycles"][name]


def write_tiny_cycle(path: Path, cruise_mps: float = 10.0) -> Path:
    """20 s for real-time tests: 2 s idle, 8 s accelerate, 5 s cruise, 4 s brake, 1 s idle."""
    rows = ["time_s,speed_mps"]
    for t in range(21):
        if t < 2:
            v = 0.0
        elif t < 10:
            v = cruise_mps * (t - 2) / 8
        elif t < 15:
            v = cruise_mps
        elif t < 19:
            v = cruise_mps * (19 - t) / 4
        else:
            v = 0.0
        rows.append(f"{t},{v:.6f}")
    path.write_text("\n".join(rows) + "\n")
    return path
