"""Helpers for plant CAN node tests: short cycles, the scripted controller process, node runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from plant_sim import can_node


def write_cycle(path: Path, rows: list[tuple[float, float]]) -> Path:
    """A ``time_s,speed_mps`` CSV cycle."""
    path.write_text("time_s,speed_mps\n" + "".join(f"{t},{v}\n" for t, v in rows))
    return path


def start_scripted(url: str, *args: str) -> subprocess.Popen:
    """``python -m plant_sim.scripted_controller`` on the hub, returned once it listens."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_sim.scripted_controller", "-i", "remote", "-c", url, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        raise RuntimeError(f"scripted controller did not start: {line!r} {proc.stderr.read()}")
    return proc


def finish(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    """Wait for a scripted controller to exit on its own; returns its stdout."""
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out + err
    return out


def run_node(url: str, cycle: str | Path, out_json: Path, *extra: str) -> tuple[int, dict]:
    """``ecoshift plant`` in this process; (exit code, JSON document)."""
    argv = ["-i", "remote", "-c", url, "--cycle", str(cycle), "--json", str(out_json)]
    rc = can_node.main([*argv, "--no-progress", *extra])
    return rc, json.loads(out_json.read_text())


def entry(doc: dict) -> dict:
    """The one cycle entry of a node JSON."""
    (name,) = doc["cycles"]
    return doc["cycles"][name]
