"""Start and stop an ``ecoshift hub`` process (shared by fixtures and tests)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time


def start_hub_process() -> tuple[subprocess.Popen, str]:
    """Start ``ecoshift hub --port 0`` and return (process, ws URL) once it listens."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "ecoshift.cli", "hub", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + 20
    line = ""
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith("hub listening on "):
            return proc, line.split("hub listening on ", 1)[1].strip()
        if proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"hub did not start: {line!r}")


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def stop_can_logger(logger: subprocess.Popen, hub: subprocess.Popen) -> None:
    """Stop python-can's ``can.logger`` on ``hub``: SIGINT, and it closes its file and exits.

    On a loaded CI host it was seen still inside its receive loop 20 s after the SIGINT (twice
    in one suite run, never alone). Then the hub goes first: the logger's ``recv`` ends with
    WebsocketClosed, and its ``finally`` closes the log file all the same, so the frames it
    recorded are kept either way.
    """
    logger.send_signal(signal.SIGINT)
    try:
        logger.wait(20)
    except subprocess.TimeoutExpired:
        try:  # for the record: what the logger's signal state was (-s or a failure shows it)
            with open(f"/proc/{logger.pid}/status", encoding="ascii") as f:
                state = [ln for ln in f.read().splitlines() if ln.startswith(("State", "Sig"))]
            print(f"can.logger still running 20 s after SIGINT: {state}", file=sys.stderr)
        except OSError:
            pass
        stop_process(hub)
        logger.wait(20)
